"""Numerical parity with lerobot 0.3.2's SmolVLA, on a tiny random checkpoint lerobot itself wrote.

Runs only where a Python with lerobot 0.3.2 is named by LEROBOT_PYTHON (see tests/lerobot_ref/README.md):
lerobot builds a tiny SmolVLM folder and a tiny SmolVLAPolicy, saves it, and records a reference on a
fixed batch; we load the saved folder with VLAPolicy.from_pretrained and compare every stage.
The project itself never imports lerobot.
"""

import json
import os
import subprocess
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from policy import VLAPolicy

LEROBOT_PYTHON = os.environ.get("LEROBOT_PYTHON")
REF = Path(__file__).parent / "lerobot_ref"
pytestmark = pytest.mark.skipif(not LEROBOT_PYTHON, reason="set LEROBOT_PYTHON to a python with lerobot==0.3.2")


@pytest.fixture(scope="module", params=["256x256", "192x256"])  # the second: a non-square camera, padded
def reference(tmp_path_factory, request):
    out = tmp_path_factory.mktemp("lerobot")
    for script, args in (("build_tiny_smolvlm.py", ["--out", out / "vlm"]),
                         ("build_tiny_smolvla.py", ["--vlm", out / "vlm", "--out", out / "ckpt", "--keys-out", out / "keys.txt"]),
                         ("make_reference.py", ["--ckpt", out / "ckpt", "--out", out / "ref.safetensors",
                                                "--image2-hw", request.param])):
        p = subprocess.run([LEROBOT_PYTHON, script, *map(str, args)], cwd=REF, capture_output=True, text=True,
                           env={**os.environ, "HF_HUB_OFFLINE": "1"})
        assert p.returncode == 0, p.stderr[-3000:]
    meta = safe_open(out / "ref.safetensors", "pt").metadata()
    return out, load_file(out / "ref.safetensors"), json.loads(meta["tasks"])


def test_matches_lerobot_smolvla(reference):
    out, ref, tasks = reference
    policy = VLAPolicy.from_pretrained(str(out / "ckpt"), vlm_model_name=str(out / "vlm")).eval()
    batch = {k[3:]: v for k, v in ref.items() if k.startswith("in.") and k not in ("in.noise", "in.time")}
    batch["task"] = tasks
    inp = policy.prepare(batch, train=True)
    assert torch.equal(inp["lang_tokens"], ref["pre.lang_tokens"])
    torch.testing.assert_close(inp["images"][1], ref["pre.image1"], atol=1e-6, rtol=0)
    torch.testing.assert_close(inp["state"], ref["pre.state_padded"], atol=1e-6, rtol=0)
    velocities = []
    suffix_forward = policy.backbone.suffix_forward
    policy.backbone.suffix_forward = lambda *a, **k: velocities.append(suffix_forward(*a, **k)) or velocities[-1]
    with torch.no_grad():
        prefix = policy.backbone.embed_prefix(inp["images"], inp["lang_tokens"], inp["lang_mask"], inp["state"])
        torch.testing.assert_close(prefix.tokens, ref["prefix.embs"], atol=1e-5, rtol=1e-5)
        cache, _, _ = policy.backbone.prefix_forward(prefix)
        for i, (k, v) in enumerate(cache):
            torch.testing.assert_close(k, ref[f"prefix.kv.{i}.key"], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(v, ref[f"prefix.kv.{i}.value"], atol=1e-5, rtol=1e-5)
        actions, _ = policy.sample_actions(batch, noise=ref["in.noise"].clone())
        for i in range(10):  # every Euler step, not just the end (small velocities would hide bugs)
            torch.testing.assert_close(velocities[i], ref["sample.v_t"][:, i], atol=1e-5, rtol=1e-5)
        assert (actions - ref["sample.actions"]).abs().max() <= 1e-5  # the bound is 1e-4
        velocities.clear()
        loss = policy(batch, noise=ref["in.noise"].clone(), time=ref["in.time"].clone())
    torch.testing.assert_close(velocities[0], ref["train.v_t"], atol=1e-5, rtol=1e-5)
    # lerobot 0.3.2 averages over all B*H*32 entries (pads zeroed); ours over valid entries only
    assert loss["per_element"].mean().item() == pytest.approx(ref["train.loss"].item(), rel=1e-5)
    assert loss["fm_loss"].item() == pytest.approx(ref["train.derived.loss_masked_steps_dims7"].item(), rel=1e-5)
