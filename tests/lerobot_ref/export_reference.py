"""The lerobot export's stored reference (tests/fixtures/lerobot_export/), made with OUR python and lerobot's:

    LEROBOT_PYTHON=/tmp/lerobot-venv/bin/python python tests/lerobot_ref/export_reference.py \\
        --out tests/fixtures/lerobot_export
    LEROBOT_PI0_PYTHON=/tmp/lerobot-pi0-venv/bin/python python tests/lerobot_ref/export_reference.py --pi0 \\
        --out tests/fixtures/lerobot_export

pi0 (ref_pi0.safetensors): build_ours_pi0 starts from tests/fixtures/pi0_lerobot (lerobot 0.3.2 hard-codes
pi0's sizes, so lerobot runs only those tiny sizes, patched in as for that fixture), adds 3 experts and
re-draws every weight; expert 1 is merged and lerobot's PI0Policy runs the export in the pi0 venv (README.md).

A tiny MoE policy of ours (build_ours: the smolvla-tiny preset, 4 experts, every weight re-drawn from a
seeded generator so the LoRA experts and every other weight move the actions) is exported with expert 2
forced (lerobot_export.export: merged into the base FFN); lerobot_export_actions.py then loads the export
with lerobot's own from_pretrained and records its actions on fixed inputs. Stored: the inputs (uint8
cameras, state, noise), lerobot's actions, a checksum of our weights and a summary of the export lerobot
loaded (export_summary), so that tests/test_lerobot_export.py rebuilds the same policy without lerobot,
exports it again and finds the same files, and compares its forced-expert actions to lerobot's.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))  # the repository root: our modules

import torch  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402

EXPERT, SEED = 2, 0
# shorter than tokenizer_max_length (48) in bytes: lerobot 0.3.2 does not truncate there, ours does
TASKS = ["put the black bowl on the plate", "open the top drawer of the cabinet"]


def build_ours():
    """smolvla-tiny with 4 LoRA experts (rank 4), every float weight re-drawn (norms 1 + N(0, 0.1), the
    rest N(0, 0.1), as build_tiny_smolvla.py does for lerobot's), random stats."""
    from policy import VLAPolicy

    policy = VLAPolicy.from_preset("smolvla-tiny", seed=SEED, num_experts=4, lora_rank=4)
    g = torch.Generator().manual_seed(SEED)
    redraw(policy, g)
    cfg = policy.config
    policy.set_normalization(
        {
            "observation.state": {
                "mean": torch.randn(cfg.state_dim, generator=g),
                "std": 0.5 + torch.rand(cfg.state_dim, generator=g),
            },
            "action": {
                "mean": torch.randn(cfg.action_dim, generator=g),
                "std": 0.5 + torch.rand(cfg.action_dim, generator=g),
            },
        }
    )
    return policy.eval()


def redraw(policy, g):
    with torch.no_grad():
        for name, p in policy.named_parameters():  # named_parameters' order is the module's: deterministic
            if p.ndim == 1 and "norm" in name:
                p.copy_(1.0 + 0.1 * torch.randn(p.shape, generator=g))
            else:
                p.copy_(0.1 * torch.randn(p.shape, generator=g))


PI0_FIXTURE = HERE.parent / "fixtures" / "pi0_lerobot"
PI0_EXPERT = 1


def build_ours_pi0():
    """The pi0 fixture's sizes and tokenizer, 3 LoRA experts (rank 4), every weight re-drawn, its stats."""
    from policy import VLAPolicy

    sizes = json.loads((PI0_FIXTURE / "sizes.json").read_text())
    policy = VLAPolicy.from_pretrained(
        str(PI0_FIXTURE / "ckpt"),
        vlm_model_name=str(PI0_FIXTURE / "tokenizer"),
        vlm_config=sizes,
        num_experts=3,
        lora_rank=4,
    )
    stats = {k: getattr(policy, k).clone() for k in ("state_mean", "state_std", "action_mean", "action_std")}
    redraw(policy, torch.Generator().manual_seed(SEED))
    with torch.no_grad():
        for k, v in stats.items():
            getattr(policy, k).copy_(v)
    return policy.eval()


def checksum(policy) -> float:
    return float(sum(t.double().abs().sum() for t in policy.state_dict().values()))


def export_summary(folder: Path) -> dict:
    """What lerobot was given, in a form that survives other CPUs' last-bit rounding: per tensor its shape,
    sum and sum of |x|; config.json without the machine's vlm path; the vlm/ files' sha1."""
    import hashlib

    tensors = load_file(folder / "model.safetensors")
    config = json.loads((folder / "config.json").read_text())
    config.pop("vlm_model_name", None)
    vlm = sorted((folder / "vlm").iterdir()) if (folder / "vlm").is_dir() else []  # SmolVLA only
    return {
        "tensors": {
            k: [list(t.shape), t.double().sum().item(), t.double().abs().sum().item()]
            for k, t in sorted(tensors.items())
        },
        "config": config,
        "vlm": {f.name: hashlib.sha1(f.read_bytes()).hexdigest() for f in vlm},
    }


def make_inputs(cfg):
    """uint8 cameras at 96x128 (resized with padding to the policy's 64), state, noise (2 samples)."""
    g = torch.Generator().manual_seed(SEED + 1)
    inputs = {
        f"in.{k}": torch.randint(0, 256, (2, 3, 96, 128), generator=g, dtype=torch.uint8)
        for k in cfg.image_keys
    }
    inputs["in.observation.state"] = torch.randn(2, cfg.state_dim, generator=g)
    inputs["in.noise"] = torch.randn(2, cfg.chunk_size, cfg.max_action_dim, generator=g)
    return inputs


def our_batch(inputs: dict) -> dict:
    batch = {k[3:]: v for k, v in inputs.items() if k.startswith("in.") and k != "in.noise"}
    return batch | {"task": list(TASKS)}


def make(out: Path, lerobot_python: str, pi0: bool = False):
    from hub import lerobot_export

    policy, expert = (build_ours_pi0(), PI0_EXPERT) if pi0 else (build_ours(), EXPERT)
    inputs = make_inputs(policy.config)
    with tempfile.TemporaryDirectory() as tmp:
        lerobot_export.export(policy, Path(tmp) / "export", expert=expert, source="build_ours()")
        save_file(inputs, Path(tmp) / "in.safetensors", metadata={"tasks": json.dumps(TASKS)})
        p = subprocess.run(
            [
                lerobot_python,
                str(HERE / "lerobot_export_actions.py"),
                "--ckpt",
                f"{tmp}/export",
                "--inputs",
                f"{tmp}/in.safetensors",
                "--out",
                f"{tmp}/actions.safetensors",
            ]
            + (["--pi0-fixture", str(PI0_FIXTURE)] if pi0 else []),
            cwd=HERE,
            capture_output=True,
            text=True,
            env={**os.environ, "HF_HUB_OFFLINE": "1"},
        )
        if p.returncode != 0:
            raise SystemExit(p.stdout[-2000:] + p.stderr[-4000:])
        print(p.stdout.strip().splitlines()[-1])
        summary = export_summary(Path(tmp) / "export")
        actions = load_file(f"{tmp}/actions.safetensors")
        from safetensors import safe_open

        lerobot_meta = safe_open(f"{tmp}/actions.safetensors", "pt").metadata()
    out.mkdir(parents=True, exist_ok=True)
    meta = {
        "tasks": json.dumps(TASKS),
        "expert": str(expert),
        "ours_checksum": repr(checksum(policy)),
        "export": json.dumps(summary),
        "made_by": "python tests/lerobot_ref/export_reference.py "
        + ("--pi0 " if pi0 else "")
        + "--out tests/fixtures/lerobot_export",
        **lerobot_meta,
    }
    name = "ref_pi0.safetensors" if pi0 else "ref.safetensors"
    save_file({**inputs, **actions}, out / name, metadata=meta)
    return out / name


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument(
        "--pi0", action="store_true", help="the pi0 reference (run lerobot with LEROBOT_PI0_PYTHON)"
    )
    ap.add_argument("--lerobot-python", default="")
    a = ap.parse_args()
    default = (
        os.environ.get("LEROBOT_PI0_PYTHON", "/tmp/lerobot-pi0-venv/bin/python")
        if a.pi0
        else os.environ.get("LEROBOT_PYTHON", "/tmp/lerobot-venv/bin/python")
    )
    print("wrote", make(a.out, a.lerobot_python or default, a.pi0))
