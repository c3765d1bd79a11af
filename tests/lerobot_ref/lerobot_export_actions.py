"""lerobot 0.3.2's own actions for an exported checkpoint (runs in the lerobot venv; export_reference.py calls it).

    python lerobot_export_actions.py --ckpt EXPORT --inputs in.safetensors --out actions.safetensors

Loads EXPORT with lerobot's SmolVLAPolicy.from_pretrained, checks that every tensor lerobot's policy holds
came from the file (the VLM's LM head, which SmolVLA never uses, is zeros there), and runs predict_action_chunk on the
inputs (cameras in [0, 1], state, explicit noise; task strings in the file's metadata), all fp32 on CPU.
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



def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--inputs", required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    torch.set_num_threads(1)
    policy = SmolVLAPolicy.from_pretrained(args.ckpt).eval()
    stored = load_file(f"{args.ckpt}/model.safetensors")
    own = policy.state_dict()
    missing = sorted(k for k in own if k not in stored)
    unexpected = sorted(k for k in stored if k not in own)
    assert not missing and not unexpected, (missing[:5], unexpected[:5])
    for k, t in stored.items():  # loaded as written, no cast on the way
        assert torch.equal(own[k].float(), t.float()) and own[k].dtype == torch.float32, k
    inputs = load_file(args.inputs)
    tasks = json.loads(safe_open(args.inputs, "pt").metadata()["tasks"])
    batch = {k[3:]: v for k, v in inputs.items() if k.startswith("in.") and k != "in.noise"}
    batch = {k: (v.float() / 255.0 if v.dtype == torch.uint8 else v) for k, v in batch.items()}
    batch["task"] = tasks
    with torch.no_grad():
        policy.reset()
        actions = policy.predict_action_chunk(batch, noise=inputs["in.noise"].clone())
    meta = {"lerobot": lerobot.__version__, "transformers": transformers.__version__, "torch": torch.__version__,
            "tensors_loaded": str(len(stored)), "not_in_export": json.dumps(sorted(set(own) - set(stored)))}
    save_file({"lerobot.actions": actions.contiguous()}, args.out, metadata=meta)
    print(json.dumps(meta), "actions", tuple(actions.shape), f"|a| mean {actions.abs().mean().item():.3f}")


if __name__ == "__main__":
    main()
