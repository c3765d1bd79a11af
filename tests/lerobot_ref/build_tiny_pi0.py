"""Build a tiny random lerobot-0.3.2 PI0Policy and save it with lerobot's own save_pretrained.

Run with a Python that has lerobot 0.3.2 and transformers 4.53 (README.md here says why not 4.51):
    python build_tiny_pi0.py --out DIR
DIR gets
  tokenizer/   a tiny Gemma-style tokenizer (<pad> 0, <eos> 1, <bos> 2, <bos> prepended, byte-level BPE
               so "\n" and any instruction encode) standing in for google/paligemma-3b-pt-224
  ckpt/        config.json + model.safetensors as PI0Policy.save_pretrained wrote them
  sizes.json   the tiny PaliGemma and expert configs (lerobot 0.3.x hard-codes them in
               PaliGemmaWithExpertConfig, so they are not in ckpt/config.json)
lerobot hard-codes the published sizes and the hub tokenizer; pi0_lerobot_patches() swaps in the tiny
ones. Weights are re-drawn (seeded, std 0.1, norm weights 1 + N(0, 0.1)) so every weight matters.
"""

import argparse
import json
from pathlib import Path

import tv_shim  # noqa: F401  (must precede lerobot/transformers)
import torch
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
from transformers import PreTrainedTokenizerFast

from build_tiny_smolvla import NORM_PREFIXES, libero_io, make_stats
from build_tiny_smolvlm import libero_like_instructions

IMAGE_SIZE = 32

# PaliGemma-shaped but tiny; text and expert share heads and head_dim (their q/k/v are concatenated),
# and differ in width (64 vs 48) so a mix-up of the two is a shape error.
PALIGEMMA = dict(
    model_type="paligemma",
    projection_dim=64,
    hidden_size=64,
    pad_token_id=0,
    bos_token_id=2,
    eos_token_id=1,
    text_config=dict(
        model_type="gemma",
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=1,
        head_dim=16,
        rms_norm_eps=1e-6,
        hidden_act="gelu_pytorch_tanh",
        hidden_activation="gelu_pytorch_tanh",
        vocab_size=None,
    ),
    vision_config=dict(
        model_type="siglip_vision_model",
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        image_size=IMAGE_SIZE,
        patch_size=8,
        projection_dim=64,
        vision_use_head=False,
    ),
)
EXPERT = dict(
    model_type="gemma",
    hidden_size=48,
    intermediate_size=96,
    num_hidden_layers=2,
    num_attention_heads=4,
    num_key_value_heads=1,
    head_dim=16,
    rms_norm_eps=1e-6,
    hidden_act="gelu_pytorch_tanh",
    hidden_activation="gelu_pytorch_tanh",
    vocab_size=None,
)
PALIGEMMA_HUB_ID = "google/paligemma-3b-pt-224"  # what lerobot 0.3.2 hard-codes for the tokenizer


def build_tokenizer(vocab_size: int = 300) -> PreTrainedTokenizerFast:
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=["<pad>", "<eos>", "<bos>"],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator([s + "\n" for s in libero_like_instructions(600)], trainer=trainer)
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", 2)])
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        pad_token="<pad>",
        eos_token="<eos>",
        bos_token="<bos>",
        model_max_length=8192,
        padding_side="right",
    )


def sizes(vocab_size: int) -> dict:
    pg = json.loads(json.dumps(PALIGEMMA))
    ex = dict(EXPERT)
    pg["text_config"]["vocab_size"] = ex["vocab_size"] = vocab_size
    return {"paligemma": pg, "expert": ex}


def pi0_lerobot_patches(tokenizer_dir: str, vocab_size: int):
    """Make lerobot 0.3.2's PI0 build the tiny sizes and read the local tokenizer (no hub access)."""
    from transformers import AutoTokenizer
    from transformers.models.auto import CONFIG_MAPPING

    from lerobot.policies.pi0 import modeling_pi0, paligemma_with_expert as pwe

    s = sizes(vocab_size)
    orig_init = pwe.PaliGemmaWithExpertConfig.__init__

    def tiny_init(self, *a, **k):
        orig_init(self, *a, **k)  # builds the published configs, then we replace them
        self.paligemma_config = CONFIG_MAPPING["paligemma"](
            **{k2: v for k2, v in s["paligemma"].items() if k2 != "model_type"}
        )
        self.gemma_expert_config = CONFIG_MAPPING["gemma"](
            **{k2: v for k2, v in s["expert"].items() if k2 != "model_type"}
        )

    pwe.PaliGemmaWithExpertConfig.__init__ = tiny_init

    class LocalTokenizer:
        @staticmethod
        def from_pretrained(name, *a, **k):
            assert name == PALIGEMMA_HUB_ID, name
            return AutoTokenizer.from_pretrained(tokenizer_dir)

    modeling_pi0.AutoTokenizer = LocalTokenizer
    return s


def make_config():
    from lerobot.policies.pi0.configuration_pi0 import PI0Config

    return PI0Config(
        device="cpu",
        chunk_size=50,
        n_action_steps=50,  # equal: 0.3.2 sizes the suffix by n_action_steps
        num_steps=10,
        proj_width=EXPERT["hidden_size"],
        resize_imgs_with_padding=(IMAGE_SIZE, IMAGE_SIZE),
        tokenizer_max_length=32,
        **libero_io(),
    )


@torch.no_grad()
def reinit(policy: torch.nn.Module, seed: int, std: float) -> dict:
    """Seeded re-draw of every float weight but the stats: norm weights 1 + N(0, 0.1), the rest N(0, std).

    Gemma's RMSNorm scales by (1 + w): with w ~ 1, forgetting the "+1" halves every normed activation.
    """
    g = torch.Generator().manual_seed(seed)
    counts = {"norm": 0, "other": 0}
    for name, p in policy.named_parameters():
        if name.startswith(NORM_PREFIXES) or not p.is_floating_point():
            continue
        is_norm = p.ndim == 1 and "norm" in name and name.endswith(".weight")
        p.copy_((1.0 if is_norm else 0.0) + (0.1 if is_norm else std) * torch.randn(p.shape, generator=g))
        counts["norm" if is_norm else "other"] += 1
    return counts


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="tiny_pi0")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--std", type=float, default=0.1)
    args = ap.parse_args()
    out = Path(args.out)

    tok = build_tokenizer()
    tok.save_pretrained(out / "tokenizer")
    s = pi0_lerobot_patches(str(out / "tokenizer"), len(tok))
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy

    torch.manual_seed(args.seed)
    policy = PI0Policy(make_config(), dataset_stats=make_stats(args.seed))
    policy.to(torch.float32)  # lerobot keeps PaliGemma and the expert layers in bf16: store fp32 weights
    counts = reinit(policy, args.seed, args.std)
    policy.save_pretrained(out / "ckpt")
    (out / "sizes.json").write_text(json.dumps(s, indent=1) + "\n")
    sd = policy.state_dict()
    print("reinit", counts, "|", len(sd), "tensors,", sum(v.numel() for v in sd.values()), "numbers")
    for k, v in sd.items():
        print(f"  {k}\t{tuple(v.shape)}\t{v.dtype}")
    ids = tok("open the drawer\n")["input_ids"]
    print("tokens", ids, tok.convert_ids_to_tokens(ids))


if __name__ == "__main__":
    main()
