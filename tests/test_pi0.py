"""pi0: parity with lerobot 0.3.2's PI0Policy, the two-pass design, zero-init MoE, sizes, key layouts.

The parity reference is a committed fixture (tests/fixtures/pi0_lerobot, ~1.3 MB): a tiny random
PI0Policy that lerobot 0.3.2 built and saved itself (tests/lerobot_ref/build_tiny_pi0.py) and its
outputs on a fixed batch (make_reference_pi0.py, lerobot forced to fp32). With LEROBOT_PYTHON set to a
python with lerobot 0.3.2 + transformers 4.53, the fixture is also rebuilt from scratch and checked.
"""

import json
import os
import subprocess
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

import pi0
from backbone import VLAConfig
from layers import attend, attention_mask, project_qkv
from router import Routing

FIXTURE = Path(__file__).parent / "fixtures" / "pi0_lerobot"
REF_SCRIPTS = Path(__file__).parent / "lerobot_ref"
LEROBOT_PYTHON = os.environ.get("LEROBOT_PYTHON")
ATOL = RTOL = 1e-4  # fp32 against fp32; the error seen is ~2e-5 at |v| ~ 5 (upstream's: 5e-3 / 1e-2)


def regenerated(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pi0_lerobot")
    for script, args in (("build_tiny_pi0.py", ["--out", out]), ("make_reference_pi0.py", ["--dir", out])):
        p = subprocess.run([LEROBOT_PYTHON, script, *map(str, args)], cwd=REF_SCRIPTS, capture_output=True,
                           text=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})
        assert p.returncode == 0, p.stderr[-3000:]
    return out


@pytest.fixture(scope="module", params=["committed"] + (["regenerated"] if LEROBOT_PYTHON else []))
def fixture_dir(request, tmp_path_factory):
    return FIXTURE if request.param == "committed" else regenerated(tmp_path_factory)


def fixture_backbone(d: Path, **overrides):
    sizes = json.loads((d / "sizes.json").read_text())
    cfg = VLAConfig(backbone="pi0", vlm_config=sizes, image_size=32, tokenizer_max_length=32, **overrides)
    bb = pi0.Pi0Backbone(cfg).eval()
    mapped = {}
    for key, t in load_file(d / "ckpt" / "model.safetensors").items():
        ours = pi0.map_lerobot_key(key)
        if ours is not None:
            mapped[ours.removeprefix("backbone.")] = t
    missing, unexpected = bb.load_state_dict(mapped, strict=False)
    assert not unexpected and all(".lora_" in k for k in missing)
    return bb


def reference(d: Path):
    ref = load_file(d / "ref.safetensors")
    return ref, safe_open(d / "ref.safetensors", "pt").metadata()


@torch.no_grad()
def euler_velocities(bb, ref, images=None, routing=None):
    """Our prefix pass + 10 cached suffix passes on lerobot's preprocessed inputs, at lerobot's times."""
    images = images or [ref["pre.image0"], ref["pre.image1"]]
    state = ref["pre.state_padded"]
    cache, pad, _ = bb.prefix_forward(bb.embed_prefix(images, ref["pre.lang_tokens"], ref["pre.lang_masks"], state))
    x, vs = ref["in.noise"].clone(), []
    for s in range(ref["sample.time"].shape[1]):
        vs.append(bb.suffix_forward(bb.embed_suffix(x, ref["sample.time"][:, s], state), cache, pad, routing))
        x = x + (-1.0 / len(ref["sample.time"][0])) * vs[-1]
    return torch.stack(vs, 1), x


def test_backbone_matches_lerobot_pi0(fixture_dir):
    bb = fixture_backbone(fixture_dir)
    ref, meta = reference(fixture_dir)
    assert meta["check_joint_vs_cached_max_abs"] == "0.000e+00"  # lerobot's own joint pass == its cache
    with torch.no_grad():
        prefix = bb.embed_prefix([ref["pre.image0"], ref["pre.image1"]], ref["pre.lang_tokens"],
                                 ref["pre.lang_masks"], ref["pre.state_padded"])
        emb, pad, flags, _ = prefix
        torch.testing.assert_close(emb, ref["prefix.embs"], atol=1e-6, rtol=1e-6)
        assert torch.equal(pad, ref["prefix.pad_masks"]) and torch.equal(flags, ref["prefix.att_masks"])
        cache, _, _ = bb.prefix_forward(prefix)
        for i, (k, v) in enumerate(cache):
            torch.testing.assert_close(k, ref[f"prefix.kv.{i}.key"], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(v, ref[f"prefix.kv.{i}.value"], atol=1e-5, rtol=1e-5)
    v, x = euler_velocities(bb, ref)
    for s in range(v.shape[1]):  # every Euler step, not only the end
        torch.testing.assert_close(v[:, s], ref["sample.v_t"][:, s], atol=ATOL, rtol=RTOL)
    torch.testing.assert_close(x, ref["sample.x_final"], atol=ATOL, rtol=RTOL)


def causal_actions(pad, flags):
    """An injected bug: SmolVLA's causal actions instead of pi0's bidirectional ones."""
    return attention_mask(pad, torch.ones_like(flags))


@pytest.mark.parametrize("bug", ["swapped cameras", "no sqrt(width) on language", "causal actions", "RoPE base 1e3"])
def test_parity_catches_injected_bugs(bug, monkeypatch):
    """The comparison above fails far outside its tolerance for each of these bugs."""
    bb = fixture_backbone(FIXTURE, rope_base=1000.0 if bug == "RoPE base 1e3" else 10000.0)
    ref, _ = reference(FIXTURE)
    images = [ref["pre.image1"], ref["pre.image0"]] if bug == "swapped cameras" else None
    if bug.startswith("no sqrt"):
        bb.vlm.language_model.embed_tokens.weight.data /= bb.vlm_width ** 0.5
    if bug == "causal actions":
        monkeypatch.setattr(pi0, "attention_mask", lambda pad, flags: (
            causal_actions(pad, flags) if flags.shape[1] == ref["in.noise"].shape[1] + 1 else attention_mask(pad, flags)))
    v, _ = euler_velocities(bb, ref, images)
    assert (v - ref["sample.v_t"]).abs().max() > 100 * ATOL


def joint_pass(bb, prefix, suffix):
    """The reference computation: one pass over [prefix; suffix] with the full cumsum mask, as lerobot does."""
    emb, pad, flags, _ = prefix
    B, Ls, hd = suffix.shape[0], suffix.shape[1], bb.head_dim
    s_flags = torch.zeros(B, Ls, dtype=torch.bool)
    s_flags[:, :2] = True
    pad_all = torch.cat([pad, torch.ones(B, Ls, dtype=torch.bool)], 1)
    mask = attention_mask(pad_all, torch.cat([flags, s_flags], 1))
    pos = pad_all.long().cumsum(1) - 1
    xs = [emb, suffix]
    for layers in zip(bb.vlm.language_model.layers, bb.expert.layers):
        qkvs = [project_qkv(l.self_attn, l.input_layernorm(x), p, bb.cfg.rope_base, hd)
                for l, x, p in zip(layers, xs, (pos[:, :emb.shape[1]], pos[:, emb.shape[1]:]))]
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
        prefix = bb.embed_prefix([ref["pre.image0"], ref["pre.image1"]], ref["pre.lang_tokens"],
                                 ref["pre.lang_masks"], ref["pre.state_padded"])
        suffix = bb.embed_suffix(ref["in.noise"], ref["in.time"], ref["pre.state_padded"])
        cache, pad, _ = bb.prefix_forward(prefix)
        torch.testing.assert_close(bb.suffix_forward(suffix, cache, pad), joint_pass(bb, prefix, suffix),
                                   atol=1e-5, rtol=1e-5)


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
    """Our modules at the published sizes, on the meta device: lerobot's counts, without the expert lm_head."""
    with torch.device("meta"):
        bb = pi0.Pi0Backbone(VLAConfig(backbone="pi0", vlm_config=pi0.published_vlm_config(), image_size=224,
                                       num_experts=16, lora_rank=16))
    groups = pi0.parameter_groups(bb)
    assert groups == {"siglip+projector": 414_803_696, "gemma": 2_508_531_712, "expert+projections": 314_713_120,
                      "lora": 70_778_880}  # LoRA: 18 layers x 3 projections x 16 x 16 x (1024 + 4096)
    assert sum(groups.values()) - groups["lora"] == 3_238_048_528
    assert bb.context_dim == 2048 + 1024


def lerobot_layouts(sd: dict) -> dict:
    """The fixture's keys (lerobot 0.3.2 under transformers >= 4.52) rewritten into the other two layouts."""
    old = {}  # lerobot/pi0 on the hub: transformers < 4.52 PaliGemma names
    for k, v in sd.items():
        k2 = (k.replace("paligemma.model.language_model.", "paligemma.language_model.model.")
              .replace("paligemma.model.vision_tower.", "paligemma.vision_tower.")
              .replace("paligemma.model.multi_modal_projector.", "paligemma.multi_modal_projector.")
              .replace("paligemma.lm_head.", "paligemma.language_model.lm_head."))
        old[k2] = v
    new = {k.removeprefix("model."): v for k, v in sd.items()}  # lerobot >= 0.4 (lerobot/pi0_base)
    return {"0.3.2": sd, "lerobot/pi0": old, "lerobot/pi0_base": new}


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
