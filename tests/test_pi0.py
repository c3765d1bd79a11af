"""pi0: parity with lerobot 0.3.2's PI0Policy, the two-pass design, zero-init MoE, sizes, key layouts.

The parity reference is a committed fixture (tests/fixtures/pi0_lerobot, ~1.3 MB): a tiny random
PI0Policy that lerobot 0.3.2 built and saved itself (tests/lerobot_ref/build_tiny_pi0.py) and its
outputs on a fixed batch (make_reference_pi0.py, lerobot forced to fp32). With LEROBOT_PI0_PYTHON set to
a python with lerobot 0.3.2 + transformers 4.53 (its pi0 fails on its own pin, 4.51.3: README), the
fixture is also rebuilt from scratch and checked.
"""

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

import pi0
from conftest import make_batch
from layers import attend, attention_mask, project_qkv
from policy import VLAPolicy
from router import Routing

FIXTURE = Path(__file__).parent / "fixtures" / "pi0_lerobot"
REF_SCRIPTS = Path(__file__).parent / "lerobot_ref"
LEROBOT_PI0_PYTHON = os.environ.get("LEROBOT_PI0_PYTHON")
ATOL = RTOL = 1e-4  # fp32 against fp32; the error seen is ~2e-5 at |v| ~ 5 (upstream's: 5e-3 / 1e-2)


def regenerated(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pi0_lerobot")
    for script, args in (("build_tiny_pi0.py", ["--out", out]), ("make_reference_pi0.py", ["--dir", out])):
        p = subprocess.run(
            [LEROBOT_PI0_PYTHON, script, *map(str, args)],
            cwd=REF_SCRIPTS,
            capture_output=True,
            text=True,
            env={**os.environ, "HF_HUB_OFFLINE": "1"},
        )
        assert p.returncode == 0, p.stderr[-3000:]
    return out


@pytest.fixture(scope="module", params=["committed"] + (["regenerated"] if LEROBOT_PI0_PYTHON else []))
def fixture_dir(request, tmp_path_factory):
    return FIXTURE if request.param == "committed" else regenerated(tmp_path_factory)


def load_fixture_policy(d: Path, **overrides):
    sizes = json.loads((d / "sizes.json").read_text())  # lerobot 0.3.x hard-codes them: not in ckpt/
    return VLAPolicy.from_pretrained(
        str(d / "ckpt"), vlm_model_name=str(d / "tokenizer"), vlm_config=sizes, **overrides
    ).eval()


def fixture_backbone(d: Path, **overrides):
    return load_fixture_policy(d, **overrides).backbone


def reference(d: Path):
    ref = load_file(d / "ref.safetensors")
    return ref, safe_open(d / "ref.safetensors", "pt").metadata()


@torch.no_grad()
def euler_velocities(bb, ref, images=None, routing=None):
    """Our prefix pass + 10 cached suffix passes on lerobot's preprocessed inputs, at lerobot's times."""
    images = images or [ref["pre.image0"], ref["pre.image1"]]
    state = ref["pre.state_padded"]
    cache, pad, _ = bb.prefix_forward(
        bb.embed_prefix(images, ref["pre.lang_tokens"], ref["pre.lang_masks"], state)
    )
    x, vs = ref["in.noise"].clone(), []
    for s in range(ref["sample.time"].shape[1]):
        vs.append(bb.suffix_forward(bb.embed_suffix(x, ref["sample.time"][:, s], state), cache, pad, routing))
        x = x + (-1.0 / len(ref["sample.time"][0])) * vs[-1]
    return torch.stack(vs, 1), x


def test_matches_lerobot_pi0(fixture_dir, capsys):
    policy = load_fixture_policy(fixture_dir)
    assert f"loaded 88/88 tensors from {fixture_dir / 'ckpt'}" in capsys.readouterr().out  # 95 - 7 ignored
    ref, meta = reference(fixture_dir)
    assert meta["check_joint_vs_cached_max_abs"] == "0.000e+00"  # lerobot's own joint pass == its cache
    batch = {k[3:]: v for k, v in ref.items() if k.startswith("in.") and k not in ("in.noise", "in.time")}
    batch["task"] = json.loads(meta["tasks"])
    inputs = policy.prepare(batch, train=True)
    n = inputs["lang_tokens"].shape[1]  # we pad to the longest instruction, lerobot to max_length
    assert (
        torch.equal(inputs["lang_tokens"], ref["pre.lang_tokens"][:, :n])
        and not ref["pre.lang_masks"][:, n:].any()
    )
    assert torch.equal(inputs["lang_mask"], ref["pre.lang_masks"][:, :n])
    assert ref["pre.lang_tokens"][0, 0] == 2  # <bos> first
    for i in range(2):  # camera 2 is 30 x 40: resized to 24 x 32 and padded at the top
        assert torch.equal(inputs["images"][i], ref[f"pre.image{i}"])
    torch.testing.assert_close(inputs["state"], ref["pre.state_padded"], atol=1e-6, rtol=0)
    torch.testing.assert_close(inputs["actions"], ref["pre.action_padded"], atol=1e-6, rtol=0)
    bb = policy.backbone
    with torch.no_grad():
        prefix = bb.embed_prefix(
            inputs["images"], inputs["lang_tokens"], inputs["lang_mask"], inputs["state"]
        )
        Lp = prefix.tokens.shape[1]
        torch.testing.assert_close(prefix.tokens, ref["prefix.embs"][:, :Lp], atol=1e-6, rtol=1e-6)
        assert torch.equal(prefix.pad, ref["prefix.pad_masks"][:, :Lp])
        assert torch.equal(prefix.block_starts, ref["prefix.att_masks"][:, :Lp])
        real = prefix.pad  # (B, Lp); lerobot's prefix has more padding after the language tokens
        pos = real.long().cumsum(1) - 1  # as layers.prefix_pass positions the prefix
        assert torch.equal(pos[real], ref["prefix.position_ids"][:, :Lp][real])
        assert torch.equal(attention_mask(real, prefix.block_starts), ref["prefix.att_2d_masks"][:, :Lp, :Lp])
        mask, s_pos = bb.suffix_layout(real, ref["suffix.embs"].shape[1])  # the joint pass's suffix rows:
        ref_rows = ref["suffix.att_2d_masks"][:, -mask.shape[1] :]  # (B, Ls, Lp_lerobot + Ls)
        assert torch.equal(mask, torch.cat([ref_rows[:, :, :Lp], ref_rows[:, :, -mask.shape[1] :]], 2))
        assert not ref_rows[:, :, Lp : -mask.shape[1]].any()  # lerobot's extra padding: never attended
        assert torch.equal(s_pos, ref["suffix.position_ids"][:, -mask.shape[1] :])
        cache, _, _ = bb.prefix_forward(
            prefix
        )  # padding tokens' K/V differ (lerobot has more of them) and are never attended to
        for i, (k, v) in enumerate(cache):
            torch.testing.assert_close(k[real], ref[f"prefix.kv.{i}.key"][:, :Lp][real], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(
                v[real], ref[f"prefix.kv.{i}.value"][:, :Lp][real], atol=1e-5, rtol=1e-5
            )
    velocities, suffix_forward = [], bb.suffix_forward
    bb.suffix_forward = lambda *a, **k: velocities.append(suffix_forward(*a, **k)) or velocities[-1]
    actions, _ = policy.sample_actions(batch, noise=ref["in.noise"].clone())
    for s in range(10):  # every Euler step, not only the end
        torch.testing.assert_close(velocities[s], ref["sample.v_t"][:, s], atol=ATOL, rtol=RTOL)
    torch.testing.assert_close(actions, ref["sample.actions"], atol=ATOL, rtol=RTOL)
    velocities.clear()
    with torch.no_grad():
        out = policy(batch, noise=ref["in.noise"].clone(), time=ref["in.time"].clone())
    torch.testing.assert_close(velocities[0], ref["train.v_t"], atol=ATOL, rtol=RTOL)
    torch.testing.assert_close(out["per_element"], ref["train.losses"], atol=ATOL, rtol=RTOL)
    # lerobot 0.3.2's loss: the mean over all B*H*32 entries, padded steps zeroed; ours: valid entries only
    lerobot_loss = (out["per_element"] * ~inputs["is_pad"][..., None]).mean()
    assert lerobot_loss.item() == pytest.approx(ref["train.loss"].item(), rel=1e-5)


def causal_actions(pad, flags):
    """An injected bug: SmolVLA's causal actions instead of pi0's bidirectional ones."""
    return attention_mask(pad, torch.ones_like(flags))


@pytest.mark.parametrize(
    "bug", ["swapped cameras", "no sqrt(width) on language", "causal actions", "RoPE base 1e3"]
)
def test_parity_catches_injected_bugs(bug, monkeypatch):
    """The comparison above fails far outside its tolerance for each of these bugs."""
    bb = fixture_backbone(FIXTURE, rope_base=1000.0 if bug == "RoPE base 1e3" else 10000.0)
    ref, _ = reference(FIXTURE)
    images = [ref["pre.image1"], ref["pre.image0"]] if bug == "swapped cameras" else None
    if bug.startswith("no sqrt"):
        bb.vlm.language_model.embed_tokens.weight.data /= bb.vlm_width**0.5
    if bug == "causal actions":
        monkeypatch.setattr(pi0, "attention_mask", causal_actions)  # pi0.py builds only the suffix's mask
    v, _ = euler_velocities(bb, ref, images)
    assert (v - ref["sample.v_t"]).abs().max() > 100 * ATOL


def joint_pass(bb, prefix, suffix):
    """The reference computation: one pass over [prefix; suffix] with the full cumsum mask, as lerobot
    does."""
    emb, pad, flags, _ = prefix
    B, Ls, hd = suffix.shape[0], suffix.shape[1], bb.head_dim
    s_flags = torch.zeros(B, Ls, dtype=torch.bool)
    s_flags[:, :2] = True
    pad_all = torch.cat([pad, torch.ones(B, Ls, dtype=torch.bool)], 1)
    mask = attention_mask(pad_all, torch.cat([flags, s_flags], 1))
    pos = pad_all.long().cumsum(1) - 1
    xs = [emb, suffix]
    for layers in zip(bb.vlm.language_model.layers, bb.expert.layers):
        qkvs = [
            project_qkv(l.self_attn, l.input_layernorm(x), p, bb.cfg.rope_base, hd)
            for l, x, p in zip(layers, xs, (pos[:, : emb.shape[1]], pos[:, emb.shape[1] :]))
        ]
        q, k, v = (torch.cat(t, 1) for t in zip(*qkvs))
        out = attend(q, k, v, mask)
        outs = out.split([emb.shape[1], Ls], dim=1)
        xs = [x + l.self_attn.o_proj(o) for x, l, o in zip(xs, layers, outs)]
        xs = [x + l.mlp(l.post_attention_layernorm(x)) for x, l in zip(xs, layers)]
    return bb.action_out_proj(bb.expert.norm(xs[1][:, 1:]))


def test_two_pass_equals_one_joint_pass():
    bb = fixture_backbone(FIXTURE)
    ref, _ = reference(FIXTURE)
    with torch.no_grad():
        prefix = bb.embed_prefix(
            [ref["pre.image0"], ref["pre.image1"]],
            ref["pre.lang_tokens"],
            ref["pre.lang_masks"],
            ref["pre.state_padded"],
        )
        suffix = bb.embed_suffix(ref["in.noise"], ref["in.time"], ref["pre.state_padded"])
        cache, pad, _ = bb.prefix_forward(prefix)
        torch.testing.assert_close(
            bb.suffix_forward(suffix, cache, pad), joint_pass(bb, prefix, suffix), atol=1e-5, rtol=1e-5
        )


def test_zero_init_moe_equals_dense():
    dense = fixture_backbone(FIXTURE)
    moe = fixture_backbone(FIXTURE, num_experts=4, top_k=2)
    ref, _ = reference(FIXTURE)
    routing = Routing(torch.tensor([[0, 3], [2, 1]]), torch.tensor([[0.7, 0.3], [0.4, 0.6]]))
    v_dense, _ = euler_velocities(dense, ref)
    v_moe, _ = euler_velocities(moe, ref, routing=routing)
    torch.testing.assert_close(v_moe, v_dense, atol=1e-6, rtol=0)
    torch.nn.init.normal_(moe.expert.layers[1].mlp.lora_B_down, std=1.0)  # not trivially: B != 0 moves it
    assert (euler_velocities(moe, ref, routing=routing)[0] - v_dense).abs().max() > 1e-3


def test_published_sizes_parameter_counts():
    """Our modules at the published sizes, on the meta device: lerobot's counts, without the expert
    lm_head."""
    bb = pi0.published_on_meta(num_experts=16, lora_rank=16)
    groups = pi0.parameter_groups(bb)
    assert groups == {
        "siglip+projector": 414_803_696,
        "gemma": 2_508_531_712,
        "expert+projections": 314_713_120,
        "lora": 70_778_880,
    }  # LoRA: 18 layers x 3 projections x 16 x 16 x (1024 + 4096)
    assert sum(groups.values()) - groups["lora"] == 3_238_048_528
    assert bb.context_dim == 2048 + 1024


def lerobot_layouts(sd: dict) -> dict:
    """The fixture's keys (lerobot 0.3.2 under transformers >= 4.52) rewritten into the other two layouts."""
    old = {}  # lerobot/pi0 on the hub: transformers < 4.52 PaliGemma names
    for k, v in sd.items():
        k2 = (
            k.replace("paligemma.model.language_model.", "paligemma.language_model.model.")
            .replace("paligemma.model.vision_tower.", "paligemma.vision_tower.")
            .replace("paligemma.model.multi_modal_projector.", "paligemma.multi_modal_projector.")
            .replace("paligemma.lm_head.", "paligemma.language_model.lm_head.")
        )
        old[k2] = v
    new = {k.removeprefix("model."): v for k, v in sd.items()}  # lerobot >= 0.4 (lerobot/pi0_base)
    return {"0.3.2": sd, "lerobot/pi0": old, "lerobot/pi0_base": new}


@pytest.mark.parametrize("layout", ["lerobot/pi0", "lerobot/pi0_base"])
def test_loads_every_lerobot_layout(tmp_path, layout, capsys):
    sd = lerobot_layouts(load_file(FIXTURE / "ckpt" / "model.safetensors"))[layout]
    (tmp_path / "ckpt").mkdir()
    save_file(sd, tmp_path / "ckpt" / "model.safetensors")
    shutil.copy(FIXTURE / "ckpt" / "config.json", tmp_path / "ckpt")
    for name in ("sizes.json", "tokenizer"):
        (tmp_path / name).symlink_to(FIXTURE / name)
    got = load_fixture_policy(tmp_path).state_dict()
    assert "loaded 88/88 tensors" in capsys.readouterr().out
    want = load_fixture_policy(FIXTURE).state_dict()
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)


def test_pi05_and_wrong_checkpoints_are_refused(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"type": "pi05"}))
    with pytest.raises(NotImplementedError, match="pi0.5"):
        VLAPolicy.from_pretrained(str(tmp_path))
    cfg = json.loads((FIXTURE / "ckpt" / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps(cfg | {"paligemma_variant": "gemma_2b_lora"}))
    with pytest.raises(NotImplementedError, match="variants"):
        VLAPolicy.from_pretrained(str(tmp_path))


def test_key_map_covers_every_layout():
    sd = load_file(FIXTURE / "ckpt" / "model.safetensors")
    targets = None
    for name, layout in lerobot_layouts(sd).items():
        mapped = {k: pi0.map_lerobot_key(k) for k in layout}
        assert name == "0.3.2" or set(layout) != set(sd)
        ignored = sorted(k for k, v in mapped.items() if v is None)
        assert all("gemma_expert.lm_head" in k or "normalize_" in k for k in ignored) and len(ignored) == 7
        got = {v for v in mapped.values() if v is not None}
        assert "backbone.vlm.language_model.embed_tokens.weight" in got  # from the tied lm_head
        targets = targets or got
        assert got == targets
    with pytest.raises(NotImplementedError, match="pi0.5"):
        pi0.map_lerobot_key("model.time_mlp_in.weight")
    with pytest.raises(KeyError, match="pi0.LEROBOT_KEY_MAP"):
        pi0.map_lerobot_key("model.vlm_with_expert.lm_expert.norm.weight")  # a SmolVLA key


def test_pi0_tiny_trains_and_runs_in_libero(tmp_path):
    """train.py --backbone pi0-tiny for a few steps, then its checkpoint through a few LIBERO steps."""
    pytest.importorskip("libero.libero")
    import sys

    from data.writer import write_dataset
    from test_data import make_episodes

    root = Path(__file__).resolve().parents[1]
    data = write_dataset(
        tmp_path / "data", make_episodes(lengths=(30, 20), tasks=("pick up the bowl", "open it"))
    )
    cmd = [
        sys.executable,
        "train.py",
        "--backbone",
        "pi0-tiny",
        f"--dataset={data}",
        "--num-experts=4",
        "--steps=3",
        "--batch-size=4",
        "--log-every=1",
        "--val-every=0",
        f"--out-dir={tmp_path}",
        "--run-name=run",
    ]
    p = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    assert "step 00002/3" in p.stdout and "experts 4 x rank 16" in p.stdout
    cmd = [
        sys.executable,
        "eval_libero.py",
        f"--policy={tmp_path / 'run' / 'ckpt'}",
        "--suite=libero_10",
        "--tasks=2",
        "--trials=1",
        "--max-steps=4",
        "--n-action-steps=2",
        "--workers=0",
        f"--out-dir={tmp_path}",
        "--name=ev",
    ]
    p = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    header, episode = map(json.loads, (tmp_path / "ev.jsonl").read_text().splitlines())
    assert header["protocol"]["backbone"] == "pi0-tiny" and header["protocol"]["num_experts"] == 4
    assert (
        episode["error"] is None and episode["steps"] == 4 and [c["t"] for c in episode["chunks"]] == [0, 2]
    )


def test_frozen_vlm_prefix_builds_no_graph():
    """With the VLM frozen nothing in pi0's prefix needs a gradient, so training keeps none of its
    activations."""
    policy = VLAPolicy.from_preset("pi0-tiny", num_experts=4)
    assert policy.tokenizer("open the drawer")["input_ids"][0] == 2  # <bos>, as PaliGemma's tokenizer
    for name, p in policy.named_parameters():
        p.requires_grad_(not name.startswith("backbone.vlm."))
    cache, _, context = policy.encode(policy.prepare(make_batch(size=40), train=True))
    assert not any(k.requires_grad or v.requires_grad for k, v in cache)
    assert context.requires_grad  # its W_s s half: state_proj still learns through the router


def test_delta_actions_wrap_the_model_exactly(batch):
    """delta_action_dims=6 (openpi LIBERO): the model sees a - s on dims 0-5 and its output gets s added
    back."""
    plain = VLAPolicy.from_preset("pi0-tiny")
    delta = VLAPolicy.from_preset("pi0-tiny", delta_action_dims=6)
    noise = torch.randn(2, 50, 32, generator=torch.Generator().manual_seed(0))
    a_plain, a_delta = (
        plain.sample_actions(batch, noise=noise)[0],
        delta.sample_actions(batch, noise=noise)[0],
    )
    s = batch["observation.state"][:, None]
    torch.testing.assert_close(a_delta[..., :6], a_plain[..., :6] + s[..., :6])
    torch.testing.assert_close(a_delta[..., 6:], a_plain[..., 6:])
    shifted = (delta.prepare(batch, train=True)["actions"] - plain.prepare(batch, train=True)["actions"])[
        ..., :7
    ]
    torch.testing.assert_close(shifted[..., :6], -s[..., :6].expand(-1, 50, -1))  # identity stats
    assert not shifted[..., 6].any()
    with pytest.raises(ValueError, match="delta_action_dims"):
        VLAPolicy.from_preset("pi0-tiny", delta_action_dims=9)
