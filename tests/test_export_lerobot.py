"""lerobot_export.py: our policies as lerobot 0.3.2 checkpoints that lerobot's own from_pretrained loads.

The stored references (tests/fixtures/lerobot_export/ref.safetensors and ref_pi0.safetensors, made by
tests/lerobot_ref/export_reference.py) hold lerobot's actions for the export of a tiny MoE policy of ours,
SmolVLA (expert 2 merged in) and pi0 (expert 1); every run rebuilds those policies (seeded, no stored
weights), exports them again and compares their forced-expert actions. With LEROBOT_PYTHON /
LEROBOT_PI0_PYTHON naming the lerobot 0.3.2 venvs (tests/lerobot_ref/README.md) the references are made afresh
too. The round trips of the lerobot-written fixtures (tests/fixtures/smolvla_lerobot, pi0_lerobot) check the
key maps both ways.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from hub import lerobot_export
from policy import VLAPolicy

HERE = Path(__file__).parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE / "lerobot_ref"))
import export_reference as ref_maker  # noqa: E402

LEROBOT_PYTHON = os.environ.get("LEROBOT_PYTHON")
LEROBOT_PI0_PYTHON = os.environ.get(
    "LEROBOT_PI0_PYTHON"
)  # lerobot 0.3.2 + transformers 4.53 (tests/lerobot_ref)
REF = HERE / "fixtures" / "lerobot_export" / "ref.safetensors"
REFS = {"smolvla": REF, "pi0": HERE / "fixtures" / "lerobot_export" / "ref_pi0.safetensors"}
BUILD = {"smolvla": ref_maker.build_ours, "pi0": ref_maker.build_ours_pi0}
SMOLVLA, PI0 = HERE / "fixtures" / "smolvla_lerobot", HERE / "fixtures" / "pi0_lerobot"


def our_actions_against(path: Path, family: str = "smolvla"):
    """-> (our forced-expert actions, lerobot's) on the reference's inputs."""
    ref, meta = load_file(path), safe_open(path, "pt").metadata()
    policy = BUILD[family]()
    assert repr(ref_maker.checksum(policy)) == meta["ours_checksum"], (
        "build_ours() changed: remake the reference"
    )
    batch = ref_maker.our_batch(ref) | {"task": json.loads(meta["tasks"])}
    actions, _ = policy.sample_actions(batch, noise=ref["in.noise"].clone(), force_expert=int(meta["expert"]))
    return actions, ref["lerobot.actions"], policy, batch, ref


@pytest.mark.parametrize("family", ["smolvla", "pi0"])
def test_lerobot_runs_our_export_as_we_do(family):
    ours, theirs, policy, batch, ref = our_actions_against(REFS[family], family)
    assert theirs.abs().mean() > 0.5  # big enough that a wrong weight would show
    assert (ours - theirs).abs().max() <= 1e-5  # the parity tests' bound
    free, _ = policy.sample_actions(batch, noise=ref["in.noise"].clone())  # the merged expert matters
    assert (free - theirs).abs().max() > 0.1


@pytest.mark.parametrize("family", ["smolvla", "pi0"])
def test_todays_export_is_the_one_lerobot_ran(tmp_path, family):
    """Export build_ours() now: the same tensors (to float rounding: the merge's matmul), config and vlm/
    files as the export lerobot loaded when the reference was made."""
    meta = safe_open(REFS[family], "pt").metadata()
    stored = json.loads(meta["export"])
    out = lerobot_export.export(BUILD[family](), tmp_path / "export", expert=int(meta["expert"]))
    now = ref_maker.export_summary(out)
    assert now["config"] == stored["config"] and now["vlm"] == stored["vlm"]
    assert sorted(now["tensors"]) == sorted(stored["tensors"])
    for k, (shape, total, size) in stored["tensors"].items():
        assert now["tensors"][k][0] == shape, k
        assert now["tensors"][k][1:] == pytest.approx([total, size], rel=1e-6, abs=1e-6), k


def test_merging_a_forced_expert_is_exact(tmp_path):
    for preset in ("smolvla-tiny", "pi0-tiny"):
        policy = VLAPolicy.from_preset(preset, num_experts=3, lora_rank=4).eval()
        g = torch.Generator().manual_seed(0)
        with torch.no_grad():
            for name, p in policy.named_parameters():
                if ".lora_B_" in name:  # B = 0 at init would make every merge trivial
                    p.copy_(0.3 * torch.randn(p.shape, generator=g))
        for e in range(3):
            dense = lerobot_export.merge_expert(policy, e)
            assert dense.config.num_experts == 0 and dense.router is None
            assert lerobot_export.check_merge(policy, dense, e) <= 1e-5
        batch = lerobot_export.probe_batch(policy.config)
        noise = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim)
        a0, _ = lerobot_export.merge_expert(policy, 0).sample_actions(batch, noise=noise)
        a1, _ = policy.sample_actions(batch, noise=noise, force_expert=1)
        assert (a0 - a1).abs().max() > 1e-2, preset  # another expert's actions differ: the check can fail


def exported_round_trip(fixture: Path, tmp_path, **load):
    policy = VLAPolicy.from_pretrained(str(fixture / "ckpt"), **load)
    out = lerobot_export.export(policy, tmp_path / "export", source=str(fixture))
    return load_file(fixture / "ckpt" / "model.safetensors"), load_file(out / "model.safetensors"), out


def test_smolvla_fixture_round_trip_gives_back_lerobots_file(tmp_path):
    theirs, ours, out = exported_round_trip(SMOLVLA, tmp_path, vlm_model_name=str(SMOLVLA / "vlm"))
    assert sorted(ours) == sorted(theirs)
    for k in theirs:
        # unused: zeros
        want = torch.zeros_like(theirs[k]) if k == lerobot_export.SMOLVLA_LM_HEAD else theirs[k]
        assert torch.equal(ours[k], want), k
    cfg_theirs = json.loads((SMOLVLA / "ckpt" / "config.json").read_text())
    cfg_ours = json.loads((out / "config.json").read_text())
    differ = {k for k in cfg_theirs.keys() | cfg_ours.keys() if cfg_theirs.get(k) != cfg_ours.get(k)}
    assert differ == {"vlm_model_name", "input_features"}  # a folder beside the export; our input size
    assert cfg_ours["vlm_model_name"] == str((out / "vlm").resolve())
    assert sorted(p.name for p in (out / "vlm").iterdir()) == sorted(
        p.name for p in (SMOLVLA / "vlm").iterdir()
    )
    # and back: our loader reads the export as it read lerobot's file
    again = VLAPolicy.from_pretrained(str(out))
    first = VLAPolicy.from_pretrained(str(SMOLVLA / "ckpt"), vlm_model_name=str(SMOLVLA / "vlm"))
    assert all(torch.equal(a, b) for a, b in zip(again.state_dict().values(), first.state_dict().values()))


def test_pi0_fixture_round_trip_gives_back_lerobots_file(tmp_path):
    sizes = json.loads((PI0 / "sizes.json").read_text())
    theirs, ours, out = exported_round_trip(
        PI0, tmp_path, vlm_model_name=str(PI0 / "tokenizer"), vlm_config=sizes
    )
    assert sorted(set(theirs) - set(ours)) == [
        "model.paligemma_with_expert.gemma_expert.lm_head.weight"
    ]  # unused
    assert set(ours) <= set(theirs) and all(torch.equal(ours[k], theirs[k]) for k in ours)
    cfg_theirs = json.loads((PI0 / "ckpt" / "config.json").read_text())
    cfg_ours = json.loads((out / "config.json").read_text())
    assert {k for k in cfg_theirs.keys() | cfg_ours.keys() if cfg_theirs.get(k) != cfg_ours.get(k)} == {
        "input_features"
    }


def test_moe_without_a_forced_expert_and_lerobot_less_options_are_refused(tmp_path):
    policy = ref_maker.build_ours()
    with pytest.raises(SystemExit, match="lerobot has no mixture of experts: pass --expert=E"):
        lerobot_export.export(policy, tmp_path / "a")
    with pytest.raises(SystemExit, match=r"--expert=7: .* has 4 experts \(ids 0..3\)"):
        lerobot_export.export(policy, tmp_path / "a", expert=7)
    policy.config.delta_action_dims = 6
    with pytest.raises(SystemExit, match="delta_action_dims"):
        lerobot_export.export(policy, tmp_path / "a", expert=0)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    policy.config.delta_action_dims = 0
    with pytest.raises(SystemExit, match="exists and is not a lerobot checkpoint"):
        lerobot_export.export(policy, tmp_path / "mine", expert=0)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"
    assert not (tmp_path / "a").exists()


def test_command_line_export_of_a_checkpoint_of_ours(tmp_path):
    policy = ref_maker.build_ours()
    policy.save_pretrained(tmp_path / "ckpt")
    cmd = [
        sys.executable,
        "-m",
        "checkpoint",
        "export",
        "--to",
        "lerobot",
        str(tmp_path / "ckpt"),
        str(tmp_path / "out"),
    ]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode != 0 and "pass --expert=E" in p.stderr and not (tmp_path / "out").exists()
    p = subprocess.run(cmd + ["--expert=2"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    lerobot_export.export(policy, tmp_path / "direct", expert=2)
    a, b = (
        load_file(tmp_path / "out" / "model.safetensors"),
        load_file(tmp_path / "direct" / "model.safetensors"),
    )
    assert sorted(a) == sorted(b) and all(torch.equal(a[k], b[k]) for k in a)
    assert json.loads((tmp_path / "out" / "config.json").read_text())["type"] == "smolvla"


@pytest.mark.skipif(
    not LEROBOT_PYTHON, reason="set LEROBOT_PYTHON to a python with lerobot==0.3.2 to re-check live"
)
def test_fresh_lerobot_run_of_the_export_equals_the_stored_one(tmp_path):
    fresh = ref_maker.make(tmp_path, LEROBOT_PYTHON)
    stored, new = load_file(REF), load_file(fresh)
    assert sorted(stored) == sorted(new)
    for k in stored:
        torch.testing.assert_close(
            new[k], stored[k], atol=1e-5, rtol=1e-5, msg=f"{k} moved: remake the fixture"
        )
    ours, theirs, *_ = our_actions_against(fresh)
    assert (ours - theirs).abs().max() <= 1e-5


@pytest.mark.skipif(
    not LEROBOT_PI0_PYTHON,
    reason="set LEROBOT_PI0_PYTHON (lerobot 0.3.2 + transformers 4.53) to re-check live",
)
def test_fresh_lerobot_pi0_run_of_the_export_equals_the_stored_one(tmp_path):
    fresh = ref_maker.make(tmp_path, LEROBOT_PI0_PYTHON, pi0=True)
    stored, new = load_file(REFS["pi0"]), load_file(fresh)
    assert sorted(stored) == sorted(new)
    for k in stored:
        torch.testing.assert_close(
            new[k], stored[k], atol=1e-5, rtol=1e-5, msg=f"{k} moved: remake the fixture"
        )
    ours, theirs, *_ = our_actions_against(fresh, "pi0")
    assert (ours - theirs).abs().max() <= 1e-5
