"""Build a tiny lerobot-0.3.2 SmolVLAPolicy on the tiny SmolVLM folder and save it.

Run in the lerobot venv:
    python build_tiny_smolvla.py --vlm tiny_smolvlm --out tiny_smolvla_ckpt
Weights are re-drawn with a larger, seeded std so that every weight visibly moves the outputs
(lerobot's own std-0.02 init leaves the velocity ~0.1 and the sampled actions ~ the noise).
"""

import argparse
import json
from pathlib import Path

import tv_shim  # noqa: F401  (must precede lerobot/transformers)
import torch

from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

STATE_DIM, ACTION_DIM = 8, 7
NORM_PREFIXES = ("normalize_inputs", "normalize_targets", "unnormalize_outputs")


def libero_io() -> dict:
    """LIBERO's two 256x256 cameras, 8-d state and 7-d action, MEAN_STD state/action (both tiny policies)."""
    return dict(
        input_features={
            "observation.images.image": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 256, 256)),
            "observation.images.image2": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 256, 256)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        normalization_mapping={
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        },
    )


def make_config(vlm: str) -> SmolVLAConfig:
    return SmolVLAConfig(
        device="cpu",
        vlm_model_name=vlm,
        load_vlm_weights=False,
        num_vlm_layers=2,  # text config has 4: exercises truncation
        expert_width_multiplier=0.75,
        self_attn_every_n_layers=2,
        attention_mode="cross_attn",
        chunk_size=50,
        n_action_steps=50,
        num_steps=10,
        resize_imgs_with_padding=(64, 64),  # = tiny vision image_size
        **libero_io(),
    )


def make_stats(seed: int) -> dict:
    g = torch.Generator().manual_seed(seed + 1)

    def one(n):
        return {"mean": torch.randn(n, generator=g), "std": 0.5 + 1.5 * torch.rand(n, generator=g)}

    return {"observation.state": one(STATE_DIM), "action": one(ACTION_DIM)}


@torch.no_grad()
def reinit(policy: torch.nn.Module, seed: int, mat_std: float, vec_std: float) -> dict:
    """Seeded re-draw of every float weight except the normalisation stats.

    Norm weights (RMSNorm/LayerNorm) -> 1 + N(0, 0.1); other 1-D tensors (biases, LayerNorm biases
    included) -> N(0, vec_std);
    >= 2-D tensors (linear, conv, embedding) -> N(0, mat_std). Iterates in state-dict order.
    """
    g = torch.Generator().manual_seed(seed)
    counts = {"norm": 0, "vec": 0, "mat": 0}
    for name, p in policy.named_parameters():
        if name.startswith(NORM_PREFIXES) or not p.is_floating_point():
            continue
        if p.ndim == 1 and "norm" in name and name.endswith(".weight"):
            p.copy_(1.0 + 0.1 * torch.randn(p.shape, generator=g))
            counts["norm"] += 1
        elif p.ndim == 1:
            p.copy_(vec_std * torch.randn(p.shape, generator=g))
            counts["vec"] += 1
        else:
            p.copy_(mat_std * torch.randn(p.shape, generator=g))
            counts["mat"] += 1
    return counts


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--vlm", default="tiny_smolvlm")
    ap.add_argument("--out", default="tiny_smolvla_ckpt")
    ap.add_argument("--keys-out", default="tiny_smolvla_keys.txt")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mat-std", type=float, default=0.1)
    ap.add_argument("--vec-std", type=float, default=0.1)
    args = ap.parse_args()

    torch.manual_seed(args.seed)
    cfg = make_config(args.vlm)
    policy = SmolVLAPolicy(cfg, dataset_stats=make_stats(args.seed))
    counts = reinit(policy, args.seed, args.mat_std, args.vec_std)
    dtypes = sorted({str(t.dtype) for t in policy.state_dict().values()})
    print("reinit", counts, "dtypes", dtypes)
    policy.save_pretrained(args.out)

    sd = policy.state_dict()
    lines = [f"{k}\t{tuple(v.shape)}\t{str(v.dtype).replace('torch.', '')}" for k, v in sd.items()]
    Path(args.keys_out).write_text("\n".join(lines) + "\n")
    n_train = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    n_all = sum(v.numel() for v in sd.values())
    print(f"{len(sd)} keys, {n_all} numbers, trainable {n_train}")
    print("files:", sorted(p.name for p in Path(args.out).iterdir()))
    print(json.dumps(json.loads((Path(args.out) / "config.json").read_text()), indent=1)[:400])


if __name__ == "__main__":
    main()
