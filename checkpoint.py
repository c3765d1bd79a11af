"""Loading and saving policies: lerobot SmolVLA and pi0 checkpoints and our own, from folders or the hub.

Two checkpoint kinds, told apart by config.json:
- lerobot (`"type": "smolvla"`): `model.safetensors` with lerobot's key names, mapped one by one through
  smolvla.LEROBOT_KEY_MAP; the VLM's config and tokenizer come from `vlm_model_name` (hub id or folder);
  normalisation stats from the `normalize_inputs.*` buffers (lerobot <= 0.3) or from
  `policy_preprocessor_step_*_normalizer_processor.safetensors` (lerobot >= 0.4).
- lerobot pi0 (`"type": "pi0"`): the same, through pi0.LEROBOT_KEY_MAP (lerobot 0.3.x `model.` keys in
  either transformers layout, lerobot >= 0.4 without `model.`); sizes from pi0.published_vlm_config.
- ours (`"format": "vla-moe"`): our own names, the full VLAConfig (VLM config inline, so no hub access
  is needed to reload), the tokenizer in `tokenizer/`, the stats as buffers. `weights="trainable"`
  checkpoints store only what training changes and name the checkpoint they start from (`init_from`).

Every load asserts that each tensor maps, fits its shape and is finite, and that the only parameters left
uninitialised are new LoRA/router ones, which only a dense or lerobot start may lack (a MoE checkpoint of
ours must hold them all); it prints `loaded N/N tensors`. It never falls back to random weights: an
absent folder, an unreachable hub, a corrupt file or a wrong key is an error naming the file.
Saving is one atomic swap with a completeness marker written last (fileio.swap_in). A training run's
checkpoint (train.py's `run/ckpt`) is a policy of ours plus `train_state.pt` (step, optimiser, config, noise
and torch RNG states), swapped in together.
"""

import errno
import json
import os
import shutil
from dataclasses import asdict
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

import fileio
from hub import model_card
from fileio import marker, newest_complete, remove_stale, swap_in
from backbone import MOE_OPTIONS, VLAConfig, config_from_dict
from smolvla import map_lerobot_key

FORMAT = "vla-moe"
NEW_PARAM_MARKERS = (".lora_A_", ".lora_B_", "router.")  # what a pretrained SmolVLA cannot have


def resolve(id_or_dir: str, what: str = "checkpoint", allow_patterns=None) -> Path:
    """A local folder as is, or a hub repo id downloaded with huggingface_hub; clear errors otherwise."""
    p = Path(id_or_dir).expanduser()
    if not str(id_or_dir).strip():
        raise FileNotFoundError(f"no {what} given (an empty name): pass a checkpoint folder or a hub id")
    if p.is_dir():
        if not (p / "config.json").exists() and newest_complete(p / "ckpt") is not None:
            raise FileNotFoundError(
                f"{p} is a training run folder, not a {what}: pass its checkpoint, "
                f"{newest_complete(p / 'ckpt')}"
            )
        return p
    if p.is_file():
        raise FileNotFoundError(
            f"{what} {str(p)!r} is a file; a {what} is a folder holding config.json and "
            f"model.safetensors (pass the folder)"
        )
    looks_local = str(id_or_dir).startswith(("/", ".", "~")) or str(id_or_dir).count("/") != 1
    if looks_local or p.exists():
        kept = [
            str(q) for q in (p.with_name(p.name + ".incoming"), p.with_name(p.name + ".old")) if marker(q)
        ]
        hint = f"; a save was interrupted there: resume the run, or load {kept[0]}" if kept else ""
        raise FileNotFoundError(
            f"{what} folder {str(p)!r} does not exist (and it is not a hub id 'owner/name'){hint}"
        )
    try:
        from huggingface_hub import snapshot_download

        return Path(snapshot_download(repo_id=str(id_or_dir), allow_patterns=allow_patterns))
    except Exception as e:  # offline, unknown repo, gated, ...: say so, never continue without weights
        raise RuntimeError(
            f"could not get {what} {id_or_dir!r} from the Hugging Face hub ({type(e).__name__}: {e}). "
            f"If this machine is offline, download it elsewhere (`huggingface-cli download {id_or_dir} "
            f"--local-dir DIR`), copy DIR here and pass its path instead."
        ) from e


def load_vlm_config_and_tokenizer(vlm_model_name: str):
    """The SmolVLM config (as a dict) and its tokenizer, from a hub id or a local folder."""
    from transformers import AutoConfig, AutoTokenizer

    # only config and tokenizer files: SmolVLA's weights come from its own checkpoint, not the VLM's
    folder = resolve(
        vlm_model_name, what="VLM (vlm_model_name)", allow_patterns=["*.json", "*.txt", "*.model"]
    )
    try:
        cfg = AutoConfig.from_pretrained(folder)
        tokenizer = AutoTokenizer.from_pretrained(folder)
    except Exception as e:
        raise RuntimeError(
            f"cannot load the VLM config/tokenizer from {str(folder)!r} ({e}); vlm_model_name must "
            f"name a SmolVLM folder or hub id with config.json and tokenizer files"
        ) from e
    if cfg.model_type != "smolvlm":
        raise ValueError(
            f"vlm_model_name {vlm_model_name!r} is a {cfg.model_type!r} model, SmolVLA needs 'smolvlm'"
        )
    return cfg.to_dict(), tokenizer


def load_tokenizer(name: str):
    """A tokenizer alone (pi0's PaliGemma one), from a hub id or a local folder."""
    from transformers import AutoTokenizer

    folder = resolve(name, what="tokenizer (vlm_model_name)", allow_patterns=["*.json", "*.txt", "*.model"])
    try:
        return AutoTokenizer.from_pretrained(folder)
    except Exception as e:
        raise RuntimeError(
            f"cannot load a tokenizer from {str(folder)!r} ({e}); vlm_model_name must name a "
            f"folder or hub id with tokenizer files"
        ) from e


def _read(path: Path, load, what: str):
    """load(path), with errors that name the file when it is missing, truncated or not what it should be."""
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} is missing: a checkpoint folder needs config.json and model.safetensors"
        )
    try:
        return load(path)
    except (
        SafetensorError,
        OSError,
        ValueError,
    ) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise ValueError(
            f"{path} is not {what} ({e}): it is truncated or corrupt; re-save or re-download the checkpoint"
        ) from e


def read_config(path: Path) -> dict:
    """A checkpoint's JSON file (fileio.read_json), missing or corrupt named as a checkpoint's."""
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} is missing: a checkpoint folder needs config.json and model.safetensors"
        )
    return fileio.read_json(path, hint="re-save or re-download the checkpoint")


def read_tensors(path: Path) -> dict:
    return _read(path, load_file, "a readable safetensors file")


def backbone_of(id_or_dir: str) -> str | None:
    """The backbone preset a local checkpoint folder was saved from (ours: its config's; lerobot's: smolvla or
    pi0), read from its config.json alone; None for a hub id or a folder without a readable config."""
    p = Path(id_or_dir).expanduser()
    try:
        meta = fileio.read_json(p / "config.json") if p.is_dir() else None
    except (FileNotFoundError, ValueError):
        return None  # the loader itself names the problem
    if not isinstance(meta, dict):
        return None
    if meta.get("format") == FORMAT:
        return (meta.get("config") or {}).get("backbone")
    return meta.get("type") if meta.get("type") in ("smolvla", "pi0") else None


def load_pretrained(cls, id_or_dir: str, **overrides):
    folder = resolve(id_or_dir)
    meta = read_config(folder / "config.json")
    if meta.get("format") == FORMAT:
        return _load_ours(cls, folder, meta, overrides)
    if meta.get("type") == "smolvla":
        return _load_lerobot(cls, folder, meta, overrides)
    if meta.get("type") == "pi0":
        return _load_lerobot_pi0(cls, folder, meta, overrides)
    if meta.get("type") in ("pi05", "pi0.5", "pi0fast", "pi0_fast"):
        raise NotImplementedError(
            f"{folder} is a lerobot {meta['type']!r} checkpoint; only pi0 (lerobot/pi0, "
            f"lerobot/pi0_base) and SmolVLA are implemented (pi0.5 adds adaRMSNorm time "
            f"conditioning and discrete state tokens)"
        )
    raise ValueError(
        f"{folder}/config.json is neither a lerobot SmolVLA/pi0 config (type 'smolvla' | 'pi0') nor "
        f"ours (format {FORMAT!r}); got type={meta.get('type')!r}"
    )


def _load_lerobot(cls, folder: Path, lerobot_cfg: dict, overrides: dict):
    n_exp = lerobot_cfg.get("num_expert_layers", -1)
    if (
        lerobot_cfg.get("attention_mode", "cross_attn") != "cross_attn"
        or lerobot_cfg.get("add_image_special_tokens", False)
        or lerobot_cfg.get("prefix_length", -1) > 0
        or n_exp not in (-1, 0, lerobot_cfg.get("num_vlm_layers", 16))
    ):
        raise NotImplementedError(
            f"{folder}: only the published SmolVLA layout is supported (attention_mode "
            f"'cross_attn', no image special tokens, no prefix_length, one expert layer "
            f"per VLM layer)"
        )
    feats_in, feats_out = lerobot_cfg.get("input_features", {}), lerobot_cfg.get("output_features", {})
    # lerobot config fields with the same name and meaning as ours; absent ones keep VLAConfig's defaults
    shared = (
        "vlm_model_name",
        "num_vlm_layers",
        "expert_width_multiplier",
        "self_attn_every_n_layers",
        "tokenizer_max_length",
        "max_state_dim",
        "max_action_dim",
        "chunk_size",
        "num_steps",
        "min_period",
        "max_period",
    )
    cfg_fields = {k: lerobot_cfg[k] for k in shared if k in lerobot_cfg}
    cfg_fields["backbone"] = "smolvla"
    if "resize_imgs_with_padding" in lerobot_cfg:
        cfg_fields["image_size"] = lerobot_cfg["resize_imgs_with_padding"][0]
    if "observation.state" in feats_in:
        cfg_fields["state_dim"] = feats_in["observation.state"]["shape"][0]
    if "action" in feats_out:
        cfg_fields["action_dim"] = feats_out["action"]["shape"][0]
    cfg_fields |= camera_fields(feats_in, folder)
    cfg_fields.update(overrides)
    vlm_config, tokenizer = load_vlm_config_and_tokenizer(
        cfg_fields.get("vlm_model_name", VLAConfig.vlm_model_name)
    )
    cfg = config_from_dict({**cfg_fields, "vlm_config": vlm_config})
    return _fill_from_lerobot(cls(cfg, tokenizer), folder, map_lerobot_key)


def _load_lerobot_pi0(cls, folder: Path, lerobot_cfg: dict, overrides: dict):
    """lerobot's pi0: PaliGemma sizes are lerobot's hard-coded ones (pi0.published_vlm_config) unless
    `vlm_config` is overridden; `vlm_model_name` names the tokenizer (google/paligemma-3b-pt-224)."""
    import pi0

    variants = (
        lerobot_cfg.get("paligemma_variant", "gemma_2b"),
        lerobot_cfg.get("action_expert_variant", "gemma_300m"),
    )
    if variants != ("gemma_2b", "gemma_300m"):
        raise NotImplementedError(
            f"{folder}: pi0 variants {variants} are not implemented, only gemma_2b + gemma_300m"
        )
    if lerobot_cfg.get("n_action_steps", lerobot_cfg.get("chunk_size", 50)) != lerobot_cfg.get(
        "chunk_size", 50
    ):
        print(
            f"{folder}: n_action_steps != chunk_size; lerobot 0.3.2 sized pi0's suffix by n_action_steps, we "
            f"use chunk_size={lerobot_cfg.get('chunk_size', 50)}"
        )
    feats_in, feats_out = lerobot_cfg.get("input_features", {}), lerobot_cfg.get("output_features", {})
    shared = ("tokenizer_max_length", "max_state_dim", "max_action_dim", "chunk_size", "num_steps")
    cfg_fields = {k: lerobot_cfg[k] for k in shared if k in lerobot_cfg}
    cfg_fields |= {"backbone": "pi0", "vlm_model_name": pi0.PALIGEMMA_TOKENIZER, "image_size": 224}
    if "resize_imgs_with_padding" in lerobot_cfg or "image_resolution" in lerobot_cfg:
        cfg_fields["image_size"] = (
            lerobot_cfg.get("resize_imgs_with_padding") or lerobot_cfg["image_resolution"]
        )[0]
    if "observation.state" in feats_in:
        cfg_fields["state_dim"] = feats_in["observation.state"]["shape"][0]
    if "action" in feats_out:
        cfg_fields["action_dim"] = feats_out["action"]["shape"][0]
    cfg_fields |= camera_fields(feats_in, folder)
    cfg_fields.update(overrides)
    cfg_fields["vlm_config"] = cfg_fields.get("vlm_config") or pi0.published_vlm_config()
    cfg_fields["num_vlm_layers"] = cfg_fields["vlm_config"]["paligemma"]["text_config"]["num_hidden_layers"]
    tokenizer = load_tokenizer(cfg_fields["vlm_model_name"])
    return _fill_from_lerobot(cls(config_from_dict(cfg_fields), tokenizer), folder, pi0.map_lerobot_key)


def camera_fields(feats_in: dict, folder: Path) -> dict:
    """{"image_keys": the checkpoint's cameras, in the order its input_features list them}: lerobot feeds its
    images to the model in that order, so the order is part of the weights (camera 1's tokens come first).
    {} when the config lists none (then VLAConfig's (image, image2))."""
    cams = tuple(
        k
        for k, f in feats_in.items()
        if (f or {}).get("type") == "VISUAL" or k.startswith("observation.images.")
    )
    if not cams:
        print(f"{folder}: its config.json lists no camera input_features; assuming {VLAConfig.image_keys}")
        return {}
    return {"image_keys": cams}


def _fill_from_lerobot(policy, folder: Path, map_key):
    """Map every lerobot tensor through `map_key`, assign them (strictly), then the stats."""
    sd = read_tensors(folder / "model.safetensors")
    mapped = {}
    for key, t in sd.items():
        ours = map_key(key)
        if ours is None:
            continue
        if ours in mapped and not torch.equal(
            mapped[ours], t
        ):  # pi0: a tied lm_head stored beside embed_tokens
            raise ValueError(f"{folder}: two checkpoint tensors map to {ours} and differ (one is {key!r})")
        mapped[ours] = t
    _assign(policy, mapped, folder, allow_missing_stats=True)
    _set_stats_if_fitting(policy, _lerobot_stats(folder, sd), folder)
    return policy


def _lerobot_stats(folder: Path, sd: dict) -> dict | None:
    """Stats as {"observation.state": {"mean", "std"}, "action": {...}}, from either lerobot layout."""
    flat = {}
    for key, t in sd.items():  # lerobot <= 0.3: normalize_inputs.buffer_observation_state.mean
        if key.startswith(("normalize_inputs.buffer_", "normalize_targets.buffer_")):
            name, stat = key.split(".buffer_", 1)[1].rsplit(".", 1)
            flat[(name.replace("observation_", "observation."), stat)] = t
    for f in sorted(folder.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")):
        for key, t in read_tensors(f).items():  # lerobot >= 0.4: observation.state.mean
            name, stat = key.rsplit(".", 1)
            flat[(name, stat)] = t
    stats = {}
    for (name, stat), t in flat.items():
        stats.setdefault(name, {})[stat] = t
    return stats if {"observation.state", "action"} <= set(stats) else None


def _set_stats_if_fitting(policy, stats, folder):
    cfg = policy.config
    if stats is None:
        print(
            f"{folder}: no normalisation stats found; set them from your dataset (policy.set_normalization)"
        )
        return
    widths = (stats["observation.state"]["mean"].numel(), stats["action"]["mean"].numel())
    if widths != (cfg.state_dim, cfg.action_dim):
        print(
            f"{folder}: its stats are for state/action widths {widths}, the policy has "
            f"{(cfg.state_dim, cfg.action_dim)}: not loaded; set them from your dataset"
        )
        return
    try:
        policy.set_normalization(stats)
    except ValueError as e:  # lerobot initialises unset stats buffers to inf: a usable policy without them
        print(f"{folder}: its stats are not usable ({e}): not loaded; set them from your dataset")


def _assign(
    policy, tensors: dict, folder, allow_missing_stats=False, allow_missing_frozen=False, allow_new=True
):
    """Copy tensors into the policy after checking names, shapes and values; print `loaded N/N tensors`.

    allow_new: the policy's LoRA/router tensors may be absent (and stay freshly initialised) only when
    the checkpoint is a dense or lerobot one; a MoE checkpoint of ours must hold every one.
    """
    own = policy.state_dict()
    stat_names = ("state_mean", "state_std", "action_mean", "action_std")
    bad_values = [
        k
        for k, t in tensors.items()
        if t.is_floating_point() and k not in stat_names and not torch.isfinite(t).all()
    ]
    if bad_values:
        raise ValueError(
            f"{folder}: {len(bad_values)} tensors hold NaN or inf, e.g. {bad_values[:5]}: the checkpoint "
            f"is corrupt or its training diverged; use an earlier checkpoint"
        )
    unexpected = sorted(set(tensors) - set(own))
    if unexpected:
        raise KeyError(
            f"{folder}: {len(unexpected)} tensors have no place in the policy, e.g. {unexpected[:5]}"
        )
    bad = [(k, tuple(t.shape), tuple(own[k].shape)) for k, t in tensors.items() if t.shape != own[k].shape]
    if bad:
        raise ValueError(
            f"{folder}: shape mismatch (checkpoint vs policy) for {len(bad)} tensors, e.g. {bad[:3]}"
        )
    missing = set(own) - set(tensors)
    new = {k for k in missing if any(m in k for m in NEW_PARAM_MARKERS)}
    if new and not allow_new:
        raise KeyError(
            f"{folder}: this MoE checkpoint lacks {len(new)} of its LoRA/router tensors, e.g. "
            f"{sorted(new)[:5]}; it is incomplete (re-save it), they are never initialised silently"
        )
    stats = {k for k in missing if k.split(".")[0] in stat_names}
    rest = sorted(missing - new - (stats if allow_missing_stats else set()))
    if rest and not allow_missing_frozen:
        raise KeyError(f"{folder}: checkpoint lacks {len(rest)} tensors the policy needs, e.g. {rest[:5]}")
    with torch.no_grad():
        for k, t in tensors.items():
            own[k].copy_(t)
    print(
        f"loaded {len(tensors)}/{len(tensors)} tensors from {folder}"
        + (f"; {len(new)} new LoRA/router tensors initialised here" if new else "")
    )
    return rest


# the fields a trainable-only checkpoint passes on to its base checkpoint's loader
MOE_KEYS = MOE_OPTIONS + ("state_dim", "action_dim")


def _load_ours(cls, folder: Path, meta: dict, overrides: dict):
    cfg_dict = {**meta["config"], **overrides}
    base = None
    if meta.get("init_from"):  # a trainable-only checkpoint: start from its base, then overwrite
        # at the recorded sizes: a lerobot pi0 checkpoint carries none (pi0.published_vlm_config otherwise)
        keys = MOE_KEYS + ("vlm_config",)
        base = load_pretrained(cls, meta["init_from"], **{k: cfg_dict[k] for k in keys if k in cfg_dict})
    cfg = config_from_dict(cfg_dict)
    from transformers import AutoTokenizer

    if not (folder / "tokenizer").is_dir():
        raise FileNotFoundError(f"{folder}/tokenizer is missing: re-save the checkpoint with save_pretrained")
    tokenizer = AutoTokenizer.from_pretrained(folder / "tokenizer")
    policy = cls(cfg, tokenizer)
    if base is not None:
        policy.load_state_dict(base.state_dict())
    # new LoRA/router tensors only when this checkpoint is dense and the caller asks for experts
    dense = meta["config"].get("num_experts", 0) == 0
    _assign(
        policy,
        read_tensors(folder / "model.safetensors"),
        folder,
        allow_missing_frozen=base is not None,
        allow_new=dense,
    )
    return policy


def load_weights(policy, folder):
    """Copy one of our checkpoints' tensors into a policy of the same config (train.py's resume).

    A trainable-only checkpoint leaves the frozen weights as they are: the policy already holds its
    base, so the base is not loaded a second time.
    """
    folder = Path(folder)
    meta = read_config(folder / "config.json")
    _assign(
        policy,
        read_tensors(folder / "model.safetensors"),
        folder,
        allow_missing_frozen=bool(meta.get("init_from")),
        allow_new=False,
    )


def version_stamp() -> dict:
    """What wrote a checkpoint: this project's version and git commit (when run from a checkout), torch,
    transformers."""
    import subprocess
    import transformers
    from importlib.metadata import PackageNotFoundError, version

    try:
        ours = version("vla-moe")
    except PackageNotFoundError:
        ours = "unknown"
    stamp = {"vla-moe": ours}
    try:
        here = Path(__file__).resolve().parent
        commit = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--abbrev=12"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()  # "-dirty": uncommitted edits
        if commit:
            stamp["commit"] = commit
    except (OSError, subprocess.SubprocessError):
        pass
    return stamp | {"torch": torch.__version__, "transformers": transformers.__version__}


def save_policy(
    policy,
    out_dir,
    weights: str = "all",
    init_from: str | None = None,
    extra=None,
    step=None,
    training: dict | None = None,
):
    """Write config.json, model.safetensors, tokenizer/ and the README.md model card (hub/model_card.py) as
    one atomic swap (see `swap_in`). config.json carries the version stamp (`written_by`); `training` is what
    the card says about the run (train.py: run_summary).

    weights="trainable" keeps only parameters with requires_grad plus the stats, and records
    `init_from` (the checkpoint those frozen weights come from), for small training checkpoints.
    extra(folder) writes more files into the same checkpoint before it is marked complete (train.py:
    train_state.pt), so the policy and its training state are swapped in together.
    """
    sd = policy.state_dict()
    if weights == "trainable":
        if init_from is None:
            raise ValueError("weights='trainable' needs init_from, the checkpoint holding the frozen weights")
        keep = {n for n, p in policy.named_parameters() if p.requires_grad} | {
            n for n, _ in policy.named_buffers()
        }
        sd = {k: v for k, v in sd.items() if k in keep}
    meta = {
        "format": FORMAT,
        "config": asdict(policy.config),
        "init_from": init_from,
        "written_by": version_stamp(),
    }

    def write(tmp: Path):
        save_file({k: v.detach().contiguous().cpu() for k, v in sd.items()}, tmp / "model.safetensors")
        (tmp / "config.json").write_text(json.dumps(meta, indent=2))
        policy.tokenizer.save_pretrained(tmp / "tokenizer")
        (tmp / "README.md").write_text(model_card.render(meta, training))
        if extra is not None:
            extra(tmp)

    swap_in(Path(out_dir), write, step)


# ------------------------------------------------------------------ a training run's checkpoint (train.py)
TRAINED_ON = "trained_on.json"  # {"dataset", "tasks": {suite: [task ids]}}: eval_libero.py's default tasks


def trained_on(folder) -> dict | None:
    """What a run checkpoint was trained on (save_checkpoint's TRAINED_ON file), or None."""
    path = Path(folder) / TRAINED_ON
    try:
        return fileio.read_json(path) if path.is_file() else None
    except ValueError:
        return None


def save_checkpoint(run: Path, policy, opt, step: int, cfg, gen: torch.Generator, tasks: dict | None = None):
    """run/ckpt: the policy (trainable weights + init_from, or all when random-init), train_state.pt and
    trained_on.json (the dataset and its LIBERO tasks, data.lerobot_dataset.libero_tasks), swapped in
    together as one complete checkpoint (fileio.swap_in): a kill at any moment leaves the previous or the
    new one complete, and --resume finds it."""

    def provenance(folder):
        (folder / TRAINED_ON).write_text(json.dumps({"dataset": cfg.dataset, "tasks": tasks or {}}))

    def train_state(folder):
        provenance(folder)
        torch.save(
            {
                "step": step,
                "optimizer": opt.state_dict(),
                "config": asdict(cfg),
                "noise_rng": gen.get_state(),
                "torch_rng": torch.get_rng_state(),
            },
            folder / "train_state.pt",
        )

    kind = dict(
        weights="trainable" if cfg.init_from else "all",
        init_from=cfg.init_from or None,
        step=step,
        training=run_summary(run, step, cfg),
    )
    try:
        if (
            cfg.keep_every and step % cfg.keep_every == 0
        ):  # a policy for eval_libero.py --policy; before ckpt:
            save_policy(
                policy, run / "snapshots" / f"step_{step:06d}", extra=provenance, **kind
            )  # a resume redoes it
        save_policy(policy, run / "ckpt", extra=train_state, **kind)
    # what a save can raise: OSError from our own writes and torch.save, SafetensorError from save_file (a
    # full disk reaches it as "IoError(... StorageFull ...)", not as an OSError). The temp folder is gone
    # and the previous checkpoint kept, either way.
    except (OSError, SafetensorError) as e:
        last = fileio.newest_complete(run / "ckpt")
        kept = f"the last complete checkpoint, {last}, is kept" if last else "no earlier checkpoint exists"
        need = checkpoint_bytes(policy, opt, trainable=bool(cfg.init_from)) / 2**20
        free = shutil.disk_usage(run).free / 2**20
        full = (
            getattr(e, "errno", None) == errno.ENOSPC
            or "StorageFull" in str(e)
            or "No space left" in str(e)
            or need > free
        )
        advice = (
            f"the disk is full: a checkpoint needs about {need:,.0f} MiB (more with --keep-every) and "
            f"{free:,.0f} MiB are free in {run}; free space"
            if full
            else "fix the folder"
        )
        raise SystemExit(
            f"could not save the step-{step} checkpoint in {run} ({type(e).__name__}: {e}); {kept}: "
            f"{advice}, then: python train.py --resume {run}"
        )


def checkpoint_bytes(policy, opt, trainable: bool) -> int:
    """About what one run checkpoint takes on disk: the saved tensors and the optimiser's state."""
    keep = (
        {n for n, p in policy.named_parameters() if p.requires_grad} | {n for n, _ in policy.named_buffers()}
        if trainable
        else None
    )
    weights = sum(
        t.numel() * t.element_size() for k, t in policy.state_dict().items() if keep is None or k in keep
    )
    moments = sum(
        t.numel() * t.element_size()
        for st in opt.state.values()
        for t in st.values()
        if isinstance(t, torch.Tensor)
    )
    return weights + moments


def run_summary(run: Path, step: int, cfg) -> dict:
    """What the model card says about a run at `step`: its dataset and fingerprint (run/split.json) and
    the last logged losses up to that step (run/log.jsonl), both as train.py wrote them."""
    split = fileio.read_json(run / "split.json") if (run / "split.json").is_file() else {}
    losses = {}
    if (run / "log.jsonl").is_file():
        for line in (run / "log.jsonl").read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:  # a line torn by a kill
                continue
            if rec.get("step", step + 1) <= step:
                losses.update({k: rec[k] for k in ("loss", "fm_loss", "lb_loss", "val_fm_loss") if k in rec})
    return {
        "dataset": split.get("dataset", cfg.dataset),
        "fingerprint": split.get("fingerprint"),
        "step": step,
        "steps": cfg.steps,
        "losses": losses,
        "train_config": json.dumps(asdict(cfg), indent=1),
    }


def find_checkpoint(run: Path) -> tuple[Path, dict]:
    """The run's newest complete checkpoint (ckpt, or ckpt.incoming / ckpt.old after a kill mid-save) and
    its train_state. Read-only, so every DDP rank may call it; rank 0 deletes stale temp folders, and
    the next save leaves only ckpt."""
    ckpt = newest_complete(run / "ckpt")
    if ckpt is None or not (ckpt / "train_state.pt").is_file():
        raise SystemExit(
            f"--resume {run}: no complete checkpoint there (ckpt, ckpt.incoming, ckpt.old); the run "
            f"stopped before its first save: start it again without --resume"
        )
    if int(os.environ.get("RANK", 0)) == 0:
        remove_stale(run / "ckpt")
    try:
        return ckpt, torch.load(ckpt / "train_state.pt", weights_only=False)
    except Exception as e:
        raise SystemExit(
            f"--resume {run}: cannot read {ckpt / 'train_state.pt'} ({e}); start a new run "
            f"from its weights instead: --init-from={ckpt}"
        )


if __name__ == "__main__":  # python -m checkpoint export --to lerobot RUN_OR_CKPT OUT [--expert=E]
    import sys

    from hub import lerobot_export

    lerobot_export.main(sys.argv[1:])
