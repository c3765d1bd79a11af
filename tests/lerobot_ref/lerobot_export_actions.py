"""lerobot 0.3.2's own actions for an exported checkpoint (runs in the lerobot venv; export_reference.py calls
it).

    python lerobot_export_actions.py --ckpt EXPORT --inputs in.safetensors --out actions.safetensors
    python lerobot_export_actions.py --pi0-fixture ../fixtures/pi0_lerobot --ckpt EXPORT ...   # pi0 venv

Loads EXPORT with lerobot's SmolVLAPolicy (or PI0Policy) from_pretrained, checks that every tensor lerobot's
policy holds came from the file (the VLM's LM head, which SmolVLA never uses, is zeros there; pi0's expert LM
head is not written and is the only one allowed to be missing), and runs predict_action_chunk on the inputs
(cameras in [0, 1], state, explicit noise; task strings in the file's metadata), all fp32 on CPU. pi0: the
tiny sizes and tokenizer of tests/fixtures/pi0_lerobot are patched in (build_tiny_pi0.pi0_lerobot_patches) and
lerobot's bf16 casts made no-ops (make_reference_pi0.Fp32Torch), as for that fixture.
"""

import argparse
import json

import tv_shim  # noqa: F401  (must precede lerobot/transformers)
import torch
import transformers
from safetensors import safe_open
from safetensors.torch import load_file, save_file

import lerobot
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

PI0_EMBED = (
    "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"  # tied to lm_head
)
PI0_UNWRITTEN = {"model.paligemma_with_expert.gemma_expert.lm_head.weight", PI0_EMBED}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--inputs", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument(
        "--pi0-fixture", default="", help="a pi0 export: the fixture folder with sizes.json, tokenizer/"
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.pi0_fixture:
        from pathlib import Path

        from build_tiny_pi0 import pi0_lerobot_patches
        from make_reference_pi0 import Fp32Torch

        sizes = json.loads((Path(args.pi0_fixture) / "sizes.json").read_text())
        pi0_lerobot_patches(
            str(Path(args.pi0_fixture) / "tokenizer"), sizes["paligemma"]["text_config"]["vocab_size"]
        )
        from lerobot.policies.pi0 import modeling_pi0, paligemma_with_expert

        for mod in (modeling_pi0, paligemma_with_expert):
            mod.torch = Fp32Torch()
        policy = modeling_pi0.PI0Policy.from_pretrained(args.ckpt).eval()
        allowed_missing = PI0_UNWRITTEN
    else:
        policy = SmolVLAPolicy.from_pretrained(args.ckpt).eval()
        allowed_missing = set()
    stored = load_file(f"{args.ckpt}/model.safetensors")
    own = policy.state_dict()
    missing = sorted(k for k in own if k not in stored and k not in allowed_missing)
    unexpected = sorted(k for k in stored if k not in own)
    assert not missing and not unexpected, (missing[:5], unexpected[:5])
    if args.pi0_fixture:  # the file's lm_head is the embedding too (PaliGemma ties them)
        assert torch.equal(own[PI0_EMBED], stored["model.paligemma_with_expert.paligemma.lm_head.weight"])
    for k, t in stored.items():  # loaded as written, no cast on the way
        assert torch.equal(own[k].float(), t.float()) and own[k].dtype == torch.float32, k
    inputs = load_file(args.inputs)
    tasks = json.loads(safe_open(args.inputs, "pt").metadata()["tasks"])
    batch = {k[3:]: v for k, v in inputs.items() if k.startswith("in.") and k != "in.noise"}
    batch = {k: (v.float() / 255.0 if v.dtype == torch.uint8 else v) for k, v in batch.items()}
    batch["task"] = tasks
    with torch.no_grad():
        policy.reset()
        if (
            args.pi0_fixture
        ):  # 0.3.2's pi0 takes noise only in select_action, and queues the rest of the chunk
            first = policy.select_action(batch, noise=inputs["in.noise"].clone())
            actions = torch.stack([first, *policy._action_queue], dim=1)  # (B, 50, A)
        else:
            actions = policy.predict_action_chunk(batch, noise=inputs["in.noise"].clone())
    meta = {
        "lerobot": lerobot.__version__,
        "transformers": transformers.__version__,
        "torch": torch.__version__,
        "tensors_loaded": str(len(stored)),
        "not_in_export": json.dumps(sorted(set(own) - set(stored))),
    }
    save_file({"lerobot.actions": actions.contiguous()}, args.out, metadata=meta)
    print(json.dumps(meta), "actions", tuple(actions.shape), f"|a| mean {actions.abs().mean().item():.3f}")


if __name__ == "__main__":
    main()
