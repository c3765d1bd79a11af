"""Numerical parity with lerobot 0.3.2's SmolVLA, on a tiny random checkpoint lerobot itself wrote.

Every run checks the stored reference, tests/fixtures/smolvla_lerobot (see fixture.json: the commands,
the versions): lerobot built a tiny SmolVLM folder and a tiny SmolVLAPolicy, saved it, and recorded its
inputs and every stage's outputs on a fixed batch. We load the saved folder with
VLAPolicy.from_pretrained and compare each stage. With LEROBOT_PYTHON naming a Python with lerobot 0.3.2
(tests/lerobot_ref/README.md) the reference is also made afresh and must equal the stored one.
The project itself never imports lerobot.
"""

import json
import os
import subprocess
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import load_file

import fast
from fast import cpu_kernels
from policy import VLAPolicy
from test_speed_paths import ran_onednn

LEROBOT_PYTHON = os.environ.get("LEROBOT_PYTHON")
HERE = Path(__file__).parent
FIXTURE = HERE / "fixtures" / "smolvla_lerobot"
LAYOUTS = json.loads((FIXTURE / "fixture.json").read_text())["layouts"]  # second camera H x W
CAMERAS = ("observation.images.image", "observation.images.image2")


def load_reference(folder: Path, hw: str):
    """-> (policy, ref tensors, the LeRobot batch lerobot saw) from a make_fixture.py folder."""
    path = folder / f"ref_{hw}.safetensors"
    ref, meta = load_file(path), safe_open(path, "pt").metadata()
    batch = {
        k[3:]: v
        for k, v in ref.items()
        if k.startswith("in.") and k[3:] not in ("noise", "time") and not k.endswith(".low")
    }
    for key, size in zip(CAMERAS, ((256, 256), tuple(int(x) for x in meta["image2_hw"].split("x")))):
        # make_reference.expand_image: the uint8 grid, bilinear-upsampled, is the image lerobot saw
        batch[key] = F.interpolate(
            ref[f"in.{key}.low"].float() / 255.0, size=size, mode="bilinear", align_corners=False
        )
    batch["task"] = json.loads(meta["tasks"])
    policy = VLAPolicy.from_pretrained(str(folder / "ckpt"), vlm_model_name=str(folder / "vlm")).eval()
    return policy, ref, batch


@pytest.fixture(scope="module")
def fresh_fixture(tmp_path_factory):
    """make_fixture.py run afresh in the lerobot venv (only with LEROBOT_PYTHON)."""
    if not LEROBOT_PYTHON:
        pytest.skip("set LEROBOT_PYTHON to a python with lerobot==0.3.2 to remake the reference")
    out = tmp_path_factory.mktemp("lerobot")
    p = subprocess.run(
        [LEROBOT_PYTHON, str(HERE / "lerobot_ref" / "make_fixture.py"), "--out", str(out)],
        capture_output=True,
        text=True,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )
    assert p.returncode == 0, p.stdout[-1500:] + p.stderr[-3000:]
    return out


def check_parity(policy, ref, batch):
    inp = policy.prepare(batch, train=True)
    assert torch.equal(inp["lang_tokens"], ref["pre.lang_tokens"])  # the trailing "\n" included
    torch.testing.assert_close(inp["state"], ref["pre.state_padded"], atol=1e-6, rtol=0)
    velocities = []
    suffix_forward = policy.backbone.suffix_forward
    policy.backbone.suffix_forward = lambda *a, **k: (
        velocities.append(suffix_forward(*a, **k)) or velocities[-1]
    )
    with torch.no_grad():
        prefix = policy.backbone.embed_prefix(
            inp["images"], inp["lang_tokens"], inp["lang_mask"], inp["state"]
        )
        assert torch.equal(prefix.pad, ref["prefix.pad_masks"])
        torch.testing.assert_close(prefix.tokens, ref["prefix.embs"], atol=1e-5, rtol=1e-5)
        cache, _, _ = policy.backbone.prefix_forward(prefix)
        for i, (k, v) in enumerate(cache):
            torch.testing.assert_close(k, ref[f"prefix.kv.{i}.key"], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(v, ref[f"prefix.kv.{i}.value"], atol=1e-5, rtol=1e-5)
        actions, _ = policy.sample_actions(batch, noise=ref["in.noise"].clone())
        assert len(velocities) == ref["sample.v_t"].shape[1] == 10
        for i in range(10):  # every Euler step, not just the end (small velocities would hide bugs)
            torch.testing.assert_close(velocities[i], ref["sample.v_t"][:, i], atol=1e-5, rtol=1e-5)
        assert (actions - ref["sample.actions"]).abs().max() <= 1e-5  # the bound is 1e-4
        velocities.clear()
        loss = policy(batch, noise=ref["in.noise"].clone(), time=ref["in.time"].clone())
    torch.testing.assert_close(velocities[0], ref["train.v_t"], atol=1e-5, rtol=1e-5)
    # lerobot 0.3.2 averages over all B*H*32 entries (pads zeroed); ours over valid entries only
    assert loss["per_element"].mean().item() == pytest.approx(ref["train.loss"].item(), rel=1e-5)
    assert loss["fm_loss"].item() == pytest.approx(
        ref["train.derived.loss_masked_steps_dims7"].item(), rel=1e-5
    )


@pytest.mark.parametrize("hw", LAYOUTS)  # 192x256: a non-square second camera, padded
def test_matches_stored_lerobot_reference(hw):
    policy, ref, batch = load_reference(FIXTURE, hw)
    assert ref["sample.v_t"].abs().mean() > 0.1 and ref["prefix.embs"].std() > 1  # big enough to expose bugs
    check_parity(policy, ref, batch)


@pytest.mark.skipif(not cpu_kernels.ONEDNN, reason="this torch has no oneDNN (mkldnn) CPU backend")
def test_matches_stored_lerobot_reference_with_every_vlm_linear_on_onednn(monkeypatch):
    """The tiny reference never reaches cpu_kernels.ONEDNN_MIN_MACS; with it at 0, every gradient-free VLM
    linear runs on oneDNN (as SigLIP's and the prefix's do at the real size), and parity must still hold."""
    monkeypatch.setattr(cpu_kernels, "ONEDNN_MIN_MACS", 0)
    policy, ref, batch = load_reference(FIXTURE, LAYOUTS[0])
    fast.enable(policy)
    assert ran_onednn(lambda: policy.sample_actions(batch, noise=ref["in.noise"].clone()))[1]
    check_parity(policy, ref, batch)


@pytest.mark.parametrize("hw", LAYOUTS)
def test_fresh_lerobot_reference_equals_stored(fresh_fixture, hw):
    stored, fresh = (
        load_file(FIXTURE / f"ref_{hw}.safetensors"),
        load_file(fresh_fixture / f"ref_{hw}.safetensors"),
    )
    assert sorted(fresh) == sorted(stored)
    for k in stored:  # lerobot's own rounding moves with its venv's packages: a rebuild (2026-12-18) put
        # prefix.embs 1.05e-5 off at |x| <= 30 (3e-7 relative, image tokens scaled by sqrt(960)), v_t 1.4e-6
        torch.testing.assert_close(
            fresh[k], stored[k], atol=1e-5, rtol=1e-5, msg=f"{k} moved: remake the fixture"
        )
    check_parity(*load_reference(fresh_fixture, hw))
