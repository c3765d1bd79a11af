"""VLAPolicy: a backbone (backbone.py's interface: SmolVLA or pi0) + the paper's router + flow matching +
normalisation.

    batch (LeRobot keys) --prepare--> images in [-1, 1], tokens, normalised padded state
        -> backbone.embed_prefix / prefix_forward      (K, V) per VLM layer, router context c (eq. 2)
        -> router(c)                                   one Routing (indices, weights) per sample
        -> training : one t per sample, x_t, v = suffix_forward(embed_suffix(x_t, t, s), cache, pad, routing)
                      L = L_FM(v, noise - actions) + lb_coef * L_LB (+ z_coef * L_z)
        -> inference: Euler from t = 1 to 0, reusing the cache and the one routing decision
        -> actions un-normalised: a = a_norm * std + mean  (no eps on the way out, as lerobot)

Normalisation (LeRobot MEAN_STD): x_norm = (x - mean) / (std + 1e-8) for state and action.
The reported flow-matching loss averages over VALID entries only: unpadded time steps and the first
action_dim of the max_action_dim model dims. (lerobot 0.3.2 instead averages over all B*H*32 entries,
zeros included; tests/test_parity_lerobot.py recovers its number from our per-element errors.)
Loading checkpoints (lerobot's and ours) lives in checkpoint.py.
"""

import json
from dataclasses import asdict

import torch
import torch.nn as nn
import torch.nn.functional as F

import flow_matching as fm
from backbone import PRESETS, VLAConfig, backbone_class, is_tiny
from router import Router, load_balancing_loss, z_loss

NORM_EPS = 1e-8


def byte_tokenizer():
    """An offline byte-level tokenizer (256 byte tokens + <pad>) for the smolvla-tiny preset only."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    alphabet = pre_tokenizers.ByteLevel.alphabet()  # the 256 printable stand-ins for bytes
    vocab = {ch: i for i, ch in enumerate(sorted(alphabet))}
    vocab["<pad>"] = len(vocab)
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[]))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>")


def resize_with_pad(img: torch.Tensor, size: int) -> torch.Tensor:
    """Keep the aspect ratio, resize so the long side is `size` (bilinear), pad left/top with 0."""
    h, w = img.shape[-2:]
    ratio = max(w / size, h / size)
    rh, rw = int(h / ratio), int(w / ratio)
    img = F.interpolate(img, size=(rh, rw), mode="bilinear", align_corners=False)  # (B, 3, rh, rw)
    return F.pad(img, (size - rw, 0, size - rh, 0), value=0.0)  # (B, 3, size, size)


def random_shift(img: torch.Tensor, pad: int, offsets: torch.Tensor) -> torch.Tensor:
    """Training augmentation (DrQ's random shift): pad each side with `pad` edge pixels and crop back at
    offsets (B, 2) = (dy, dx) in [0, 2 pad], i.e. translate image b by (dy_b - pad, dx_b - pad) pixels."""
    B, _, H, W = img.shape
    padded = F.pad(img, (pad, pad, pad, pad), mode="replicate")  # (B, 3, H + 2 pad, W + 2 pad)
    return torch.stack(
        [padded[b, :, y : y + H, x : x + W] for b, (y, x) in enumerate(offsets.tolist())]
    )  # (B, 3, H, W)


def pad_to(x: torch.Tensor, width: int) -> torch.Tensor:
    """Zero-pad the last dim to `width`."""
    return F.pad(x, (0, width - x.shape[-1]))


def check_finite(name: str, x, shape) -> torch.Tensor:
    """A caller's noise / time: a float tensor of `shape`, finite (NaN noise would give NaN actions)."""
    if not isinstance(x, torch.Tensor) or not x.is_floating_point():
        raise TypeError(
            f"{name} must be a float torch tensor of shape {tuple(shape)}, got "
            f"{getattr(x, 'dtype', type(x).__name__)}"
        )
    if tuple(x.shape) != tuple(shape):
        raise ValueError(f"{name} has shape {tuple(x.shape)}, expected {tuple(shape)}")
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} holds NaN or inf; pass finite values (or None to draw it)")
    return x


class VLAPolicy(nn.Module):
    def __init__(self, config: VLAConfig, tokenizer):
        super().__init__()
        if config.vlm_config is None:
            raise ValueError(
                "config.vlm_config is None: build policies with VLAPolicy.from_preset / from_pretrained"
            )
        config.vlm_config = json.loads(json.dumps(config.vlm_config))  # plain JSON types, as saved
        self.config, self.tokenizer = config, tokenizer
        if config.delta_action_dims > min(config.state_dim, config.action_dim):
            raise ValueError(
                f"delta_action_dims={config.delta_action_dims} (--delta-action-dims) exceeds the "
                f"state/action widths ({config.state_dim}, {config.action_dim}); "
                "LIBERO's openpi convention is 6"
            )
        self.backbone = backbone_class(config.backbone)(config)
        if config.router_input not in ("context", "state"):
            raise ValueError(f"router_input={config.router_input!r}: context (eq. 2) or state")
        context_dim = config.max_state_dim if config.router_input == "state" else self.backbone.context_dim
        context_dim += self.backbone.action_context_dim if config.router_sees_action else 0
        self.router = (
            Router(context_dim, config.num_experts, config.top_k, config.router_hidden)
            if config.num_experts > 0
            else None
        )
        # Normalisation stats, NaN until set: using a policy without stats is an error, not a guess.
        for name, dim in (("state", config.state_dim), ("action", config.action_dim)):
            self.register_buffer(f"{name}_mean", torch.full((dim,), float("nan")))
            self.register_buffer(f"{name}_std", torch.full((dim,), float("nan")))

    # ---- construction ----------------------------------------------------------------------------
    @classmethod
    def from_preset(cls, name: str, seed: int | None = 0, **overrides) -> "VLAPolicy":
        """A randomly initialised policy of a preset. Only the tiny ones need nothing from the hub."""
        if name not in PRESETS:
            raise ValueError(f"unknown backbone preset {name!r}; choose from {sorted(PRESETS)}")
        preset = dict(PRESETS[name])
        tiny_vlm = preset.pop("tiny_vlm", {})  # the family's tiny_vlm_config arguments
        cfg = VLAConfig(backbone=name, **{**preset, **overrides})
        bb = backbone_class(name)
        if is_tiny(name):
            tokenizer = getattr(bb, "tiny_tokenizer", byte_tokenizer)()  # pi0's prepends <bos>
            cfg.vlm_config = cfg.vlm_config or bb.tiny_vlm_config(len(tokenizer), **tiny_vlm)
        elif hasattr(bb, "published_vlm_config"):  # pi0: fixed sizes; the hub folder gives the tokenizer only
            from checkpoint import load_tokenizer

            tokenizer = load_tokenizer(cfg.vlm_model_name)
            cfg.vlm_config = cfg.vlm_config or bb.published_vlm_config()
        else:
            from checkpoint import load_vlm_config_and_tokenizer

            vlm_config, tokenizer = load_vlm_config_and_tokenizer(cfg.vlm_model_name)
            cfg.vlm_config = cfg.vlm_config or vlm_config
        if seed is not None:
            torch.manual_seed(seed)
        policy = cls(cfg, tokenizer)
        if cfg.num_experts > 0 and seed is not None:
            # Base weights identical to the dense preset of the same seed (the paper's same-start
            # comparison): LoRA/router creation would otherwise shift the random stream.
            torch.manual_seed(seed)
            dense = cls(VLAConfig(**{**asdict(cfg), "num_experts": 0}), tokenizer)
            policy.load_state_dict(dense.state_dict(), strict=False)
        policy.set_normalization(None)  # identity stats until the dataset's are set
        return policy

    @classmethod
    def from_pretrained(cls, id_or_dir: str, **overrides) -> "VLAPolicy":
        """Load a lerobot SmolVLA or pi0 checkpoint, or one of ours (folder or hub id); see checkpoint.py."""
        from checkpoint import load_pretrained

        return load_pretrained(cls, id_or_dir, **overrides)

    @classmethod
    def load(
        cls, spec: str, device: str = "cpu", num_experts: int = 0, top_k: int = 1, stats: dict | None = None
    ) -> "VLAPolicy":
        """What a --policy flag names: a checkpoint (folder or hub id), or a preset name (RANDOM weights:
        smoke tests only; normalised with `stats`, or identity when None) -> the policy on `device`, in eval
        mode."""
        if spec in PRESETS:
            print(
                f"--policy={spec} is a preset: RANDOM weights, {'the dataset' if stats else 'identity'} "
                f"normalisation (smoke test only)"
            )
            policy = cls.from_preset(spec, num_experts=num_experts, top_k=top_k)
            if stats is not None:
                policy.set_normalization(stats)
        else:
            policy = cls.from_pretrained(spec)
        return policy.to(device).eval()

    def save_pretrained(self, out_dir, weights: str = "all", init_from: str | None = None):
        """Save to a folder from_pretrained reads; weights="trainable" + init_from for small checkpoints."""
        from checkpoint import save_policy

        save_policy(self, out_dir, weights=weights, init_from=init_from)

    def set_normalization(self, stats: dict | None):
        """stats in LeRobot stats.json form ({"observation.state": {"mean", "std"}, "action": ...}).

        None sets identity stats (mean 0, std 1), for random-init smoke runs. Bad stats (wrong width,
        NaN, a negative std) are refused before any buffer changes.
        """
        new = []
        for name, key in (("state", "observation.state"), ("action", "action")):
            buf_mean, buf_std = getattr(self, f"{name}_mean"), getattr(self, f"{name}_std")
            if stats is None:
                mean, std = torch.zeros_like(buf_mean), torch.ones_like(buf_std)
            else:
                if key not in stats:
                    raise KeyError(f"normalisation stats lack {key!r}; they have {sorted(stats)}")
                try:
                    mean = torch.as_tensor(stats[key]["mean"], dtype=torch.float32).flatten()
                    std = torch.as_tensor(stats[key]["std"], dtype=torch.float32).flatten()
                except (KeyError, TypeError, ValueError, RuntimeError) as e:
                    raise ValueError(
                        f"normalisation stats[{key!r}] must hold numeric 'mean' and 'std' lists "
                        f"({type(e).__name__}: {e})"
                    ) from e
                if mean.shape != buf_mean.shape or std.shape != buf_std.shape:
                    raise ValueError(
                        f"{key} stats have width {mean.numel()}, the policy expects "
                        f"{buf_mean.numel()}: set {name}_dim or use the matching dataset's stats"
                    )
                if not (torch.isfinite(mean).all() and torch.isfinite(std).all()):
                    raise ValueError(f"{key} stats hold NaN or inf: compute them from finite data")
                # a std is >= 0; 0 (a constant dimension) is fine: NORM_EPS keeps it finite
                if (std < 0).any():
                    raise ValueError(
                        f"{key} std has negative entries {std[std < 0].tolist()} at dims "
                        f"{torch.nonzero(std < 0).flatten().tolist()}: a standard deviation is >= 0"
                    )
            new.append((buf_mean, mean, buf_std, std))
        for buf_mean, mean, buf_std, std in new:
            buf_mean.copy_(mean)
            buf_std.copy_(std)

    # ---- inputs ----------------------------------------------------------------------------------
    def prepare(self, batch: dict, train: bool = False):
        """Validate a LeRobot batch and turn it into model inputs (see the module docstring).

        Images: (B, 3, H, W) float in [0, 1], or uint8 in 0..255, converted here by / 255 (what LIBERO
        and the datasets hold); floats outside [0, 1] (e.g. 0..255 floats) and NaN are refused. State
        (B, state_dim) finite; torch tensors or numpy arrays. task: B strings (one string when B = 1).
        Every key must agree on B.
        """
        cfg = self.config
        need = (
            list(cfg.image_keys)
            + ["observation.state", "task"]
            + (["action", "action_is_pad"] if train else [])
        )
        missing = [k for k in need if k not in batch]
        if missing:
            raise KeyError(f"batch lacks {missing}; a batch needs {need} (has {sorted(batch)})")
        stats = torch.cat([self.state_mean, self.state_std, self.action_mean, self.action_std])
        if torch.isnan(stats).all():
            raise RuntimeError("the policy has no normalisation stats: call policy.set_normalization(stats)")
        if not torch.isfinite(stats).all():
            raise RuntimeError(
                "the policy's normalisation stats hold NaN or inf (from a dataset with non-finite "
                "values?): set finite ones with policy.set_normalization(stats)"
            )
        device = self.state_mean.device

        def tensor(key):
            x = batch[key]
            if not isinstance(x, torch.Tensor):
                try:
                    x = torch.as_tensor(x)
                except (TypeError, ValueError, RuntimeError) as e:
                    raise TypeError(
                        f"{key} must be a torch tensor or numpy array, got {type(x).__name__}"
                    ) from e
            return x.to(device)

        state = tensor("observation.state").float()
        if state.ndim == 2 and state.shape[0] == 0:
            raise ValueError("observation.state is empty (batch size 0): pass at least one sample")
        if state.ndim != 2 or state.shape[1] != cfg.state_dim:
            raise ValueError(
                f"observation.state has shape {tuple(state.shape)}, expected (B, {cfg.state_dim})"
            )
        if not torch.isfinite(state).all():
            raise ValueError("observation.state holds NaN or inf; the policy needs finite states")
        B = state.shape[0]
        images = []
        for key in cfg.image_keys:
            img = tensor(key)
            if img.ndim != 4 or img.shape[:2] != (B, 3) or 0 in img.shape[2:]:
                raise ValueError(
                    f"{key} has shape {tuple(img.shape)}, expected (B={B}, 3, H, W) with H, W >= 1, in [0, 1]"
                )
            if img.dtype == torch.uint8:
                img = img.float() / 255.0  # 0..255 -> [0, 1], documented above
            elif img.is_floating_point():
                img = img.float()
                if not ((img >= 0) & (img <= 1)).all():  # False for NaN too
                    raise ValueError(
                        f"{key} has values outside [0, 1] (min {img.min().item():.3g}, max "
                        f"{img.max().item():.3g}): pass floats in [0, 1] or uint8 0..255"
                    )
            else:
                raise TypeError(f"{key} has dtype {img.dtype}: pass float images in [0, 1] or uint8 0..255")
            images.append(resize_with_pad(img, cfg.image_size) * 2.0 - 1.0)  # (B, 3, S, S) in [-1, 1]
        tasks = [batch["task"]] if isinstance(batch["task"], str) else batch["task"]
        if not isinstance(tasks, (list, tuple)) or not all(isinstance(t, str) for t in tasks):
            raise TypeError(
                f"task must be a list of B={B} instruction strings, got {type(batch['task']).__name__}"
            )
        if len(tasks) != B:
            raise ValueError(f"batch has {len(tasks)} task strings for {B} states")
        for i, t in enumerate(tasks):
            try:
                t.encode("utf-8")
            except UnicodeEncodeError as e:  # e.g. bytes decoded with errors="surrogateescape"
                raise ValueError(
                    f"task {i} ({t!r}) is not valid UTF-8 ({e.reason} at {e.start}): decode the "
                    f"instruction as UTF-8 text"
                ) from None
        tok = self.tokenizer(
            [t if t.endswith("\n") else t + "\n" for t in tasks],
            padding="longest",
            padding_side="right",
            max_length=cfg.tokenizer_max_length,
            truncation=True,
            return_tensors="pt",
        )
        state_norm = (state - self.state_mean) / (self.state_std + NORM_EPS)  # (B, state_dim)
        inputs = dict(
            images=images,
            lang_tokens=tok["input_ids"].to(device),
            raw_state=state,
            lang_mask=tok["attention_mask"].to(device).bool(),
            state=pad_to(state_norm, cfg.max_state_dim),
        )
        if train:
            action = tensor("action").float()
            if action.shape != (B, cfg.chunk_size, cfg.action_dim):
                raise ValueError(
                    f"action has shape {tuple(action.shape)}, expected (B, {cfg.chunk_size}, "
                    f"{cfg.action_dim}) with B = {B} as in observation.state"
                )
            if not torch.isfinite(action).all():
                raise ValueError("action holds NaN or inf; the training data must be finite")
            is_pad = tensor("action_is_pad")
            if is_pad.shape != (B, cfg.chunk_size):
                raise ValueError(
                    f"action_is_pad has shape {tuple(is_pad.shape)}, expected (B, {cfg.chunk_size}) "
                    f"with B = {B} as in observation.state"
                )
            if is_pad.dtype != torch.bool and not ((is_pad == 0) | (is_pad == 1)).all():
                raise ValueError(
                    f"action_is_pad has dtype {is_pad.dtype} with values other than 0/1: pass a bool mask"
                )
            if is_pad.bool().all():  # the masked loss would be 0 / 0, reported as 0: nothing would be learnt
                raise ValueError(
                    "action_is_pad marks every action of the batch as padding: no step is left to "
                    "learn from (a sample needs at least its first action)"
                )
            action = self.to_delta(action, state, sign=-1.0)  # openpi's LIBERO option (off by default)
            action = (action - self.action_mean) / (self.action_std + NORM_EPS)
            inputs["actions"] = pad_to(action, cfg.max_action_dim)  # (B, H, max_action_dim)
            inputs["is_pad"] = is_pad.bool()  # (B, H)
        return inputs

    def to_delta(self, action, state, sign: float):
        """a[..., :N] + sign * s[:N] for N = delta_action_dims: sign -1 before training, +1 after sampling."""
        n = self.config.delta_action_dims
        if n == 0:
            return action
        return torch.cat([action[..., :n] + sign * state[:, None, :n], action[..., n:]], dim=-1)  # (B, H, A)

    def encode(self, inputs):
        """Prefix pass: returns the per-layer K/V cache, the prefix pad mask and the router context (or, with
        router_input = state, the normalised, zero-padded state)."""
        prefix = self.backbone.embed_prefix(
            inputs["images"], inputs["lang_tokens"], inputs["lang_mask"], inputs["state"]
        )
        cache, pad, context = self.backbone.prefix_forward(prefix)
        if self.config.router_input == "state":  # the ablation: the router sees the normalised state alone
            context = inputs["state"]  # (B, max_state_dim)
        return cache, pad, context

    def route(self, context, suffix, force_expert=None):
        """One routing decision per sample (router.Routing), or None for a dense policy."""
        if self.router is None:
            if force_expert is not None:
                raise ValueError("force_expert needs a MoE policy (num_experts > 0)")
            return None
        if self.config.router_sees_action:  # + the pooled noised chunk a_t and time t
            context = torch.cat([context, self.backbone.action_context(suffix).to(context.dtype)], dim=-1)
        return self.router(context, force_expert)

    # ---- training --------------------------------------------------------------------------------
    def forward(
        self, batch: dict, noise: torch.Tensor | None = None, time: torch.Tensor | None = None
    ) -> dict:
        cfg = self.config
        inputs = self.prepare(batch, train=True)
        actions = inputs["actions"]  # (B, H, D)
        B = actions.shape[0]
        noise = (
            torch.randn_like(actions)
            if noise is None
            else check_finite("noise", noise, actions.shape).to(actions)
        )
        time = (
            fm.sample_time(B, device=actions.device)
            if time is None
            else check_finite("time", time, (B,)).to(actions)
        )
        if not ((time >= 0) & (time <= 1)).all():
            raise ValueError(
                f"time has values outside [0, 1] (min {time.min().item():.3g}, max "
                f"{time.max().item():.3g}): flow time runs from 0 (actions) to 1 (noise)"
            )
        x_t = fm.interpolate(actions, noise, time)  # (B, H, D)
        u = fm.velocity_target(actions, noise)  # (B, H, D)
        cache, pad, context = self.encode(inputs)
        suffix = self.backbone.embed_suffix(x_t, time, inputs["state"])  # (B, Ls, D_exp)
        routing = self.route(context, suffix)
        v = self.backbone.suffix_forward(suffix, cache, pad, routing).float()
        valid_dim = torch.arange(cfg.max_action_dim, device=v.device) < cfg.action_dim  # (D,)
        valid = ~inputs["is_pad"][:, :, None] & valid_dim  # (B, H, D)
        out = {
            "fm_loss": fm.masked_mse(v, u, valid),
            "routing": routing,
            "per_element": (v - u).pow(2).detach(),
        }  # (B, H, D), for parity checks
        zero = out["fm_loss"].new_zeros(())
        out["lb_loss"] = load_balancing_loss(routing) if routing else zero
        # off (0): no graph to run backward through
        out["z_loss"] = z_loss(routing) if routing and cfg.z_coef else zero
        out["loss"] = out["fm_loss"] + cfg.lb_coef * out["lb_loss"] + cfg.z_coef * out["z_loss"]
        return out

    # ---- inference -------------------------------------------------------------------------------
    @torch.no_grad()
    def sample_actions(self, batch: dict, noise=None, force_expert=None, num_steps: int | None = None):
        """-> actions (B, H, action_dim) in env units, Routing (None for dense).

        The router fires once per chunk (its context does not change across Euler steps); with
        router_sees_action it fires at every step: the first step's decision is returned, with every step's
        top-1 expert in its `steps` (B, K).
        """
        cfg = self.config
        inputs = self.prepare(batch)
        state = inputs["state"]
        shape = (state.shape[0], cfg.chunk_size, cfg.max_action_dim)
        noise = (
            torch.randn(shape, device=state.device)
            if noise is None
            else check_finite("noise", noise, shape).to(state)
        )
        cache, pad, context = self.encode(inputs)
        decisions = []

        def velocity(x_t, t):
            suffix = self.backbone.embed_suffix(x_t, t, state)
            if not decisions or cfg.router_sees_action:
                decisions.append(self.route(context, suffix, force_expert))
            return self.backbone.suffix_forward(suffix, cache, pad, decisions[-1]).float()

        x0 = fm.euler_sample(velocity, noise, num_steps or cfg.num_steps)  # (B, H, max_action_dim)
        actions = x0[:, :, : cfg.action_dim] * self.action_std + self.action_mean  # as lerobot: no eps out
        # back to absolute (if delta_action_dims)
        actions = self.to_delta(actions, inputs["raw_state"], sign=1.0)
        if cfg.router_sees_action and decisions[0] is not None:  # every step's pick, for router.chunk_expert
            return actions, decisions[0]._replace(
                steps=torch.stack([d.indices[:, 0] for d in decisions], dim=1)
            )
        return actions, decisions[0]
