"""The policy on the smolvla-tiny preset: zero-init MoE == dense, cache == joint pass, save/load, errors."""

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from layers import attend, attention_mask, project_qkv, rope
from policy import VLAPolicy, random_shift
from router import chunk_expert


def tiny(num_experts=4, top_k=1, **kw):
    return VLAPolicy.from_preset("smolvla-tiny", num_experts=num_experts, top_k=top_k, **kw)


def same_weights_moe(dense, **kw):
    """A MoE policy holding the dense policy's weights (LoRA B = 0, fresh router)."""
    moe = tiny(**kw)
    missing, unexpected = moe.load_state_dict(dense.state_dict(), strict=False)
    assert not unexpected and all(".lora_" in k or k.startswith("router.") for k in missing)
    return moe


def fixed_noise_time(B=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, 50, 32, generator=g), torch.rand(B, generator=g)


@pytest.mark.parametrize("top_k", [1, 2])
def test_zero_init_moe_reproduces_dense_exactly(batch, top_k):
    dense = tiny(num_experts=0)
    moe = same_weights_moe(dense, top_k=top_k)
    noise, time = fixed_noise_time()
    a_dense, r_dense = dense.sample_actions(batch, noise=noise)
    a_moe, r_moe = moe.sample_actions(batch, noise=noise)
    assert r_dense is None and r_moe.indices.shape == (2, top_k)
    torch.testing.assert_close(a_moe, a_dense, atol=1e-6, rtol=0)
    l_dense, l_moe = dense(batch, noise, time), moe(batch, noise, time)
    torch.testing.assert_close(l_moe["fm_loss"], l_dense["fm_loss"], atol=1e-6, rtol=0)
    # and not trivially: actions depend on the weights, so a non-zero B moves them
    torch.nn.init.normal_(moe.backbone.expert.layers[0].mlp.lora_B_up, std=1.0)
    assert (moe.sample_actions(batch, noise=noise)[0] - a_dense).abs().max() > 1e-4


def joint_velocity(policy, batch, x_t, t, routing):
    """The reference computation: one joint pass over [prefix; suffix] with the full cumsum mask.

    Built from layers.py's pieces (rope, project_qkv, attend, attention_mask): the prefix and the suffix
    attend together, so only the mask keeps the prefix from seeing the suffix.
    """
    bb = policy.backbone
    inp = policy.prepare(batch)
    prefix = bb.embed_prefix(inp["images"], inp["lang_tokens"], inp["lang_mask"], inp["state"])
    xs = bb.embed_suffix(x_t, t, inp["state"])
    xp, B, Lp, H = prefix.tokens, prefix.tokens.shape[0], prefix.tokens.shape[1], xs.shape[1]
    pad_all = torch.cat([prefix.pad, torch.ones(B, H, dtype=torch.bool)], 1)
    mask = attention_mask(
        pad_all, torch.cat([prefix.block_starts, torch.ones(B, H, dtype=torch.bool)], 1)
    )  # (B, L, L)
    pos = pad_all.long().cumsum(1) - 1
    pp, ps = pos[:, :Lp], pos[:, Lp:]
    for vl, el in zip(bb.vlm.text_model.layers, bb.expert.layers):
        va, ea, hd = vl.self_attn, el.self_attn, el.self_attn.head_dim
        qp, kp, vp = project_qkv(va, vl.input_layernorm(xp), pp, 1e4, hd)
        hs = el.input_layernorm(xs)
        if el.mode == "cross":
            op = attend(qp, kp, vp, mask[:, :Lp, :Lp])
            qs = rope(ea.q_proj(hs).view(B, H, -1, hd), ps - ps.min(1, keepdim=True).values, 1e4)
            ks = ea.k_proj(kp.flatten(2)).view(B, Lp, -1, hd)
            vs = ea.v_proj(vp.flatten(2)).view(B, Lp, -1, hd)
            os_ = attend(qs, ks, vs, mask[:, Lp:, :Lp])
        else:
            qs, ks, vs = project_qkv(ea, hs, ps, 1e4, hd)
            out = attend(torch.cat([qp, qs], 1), torch.cat([kp, ks], 1), torch.cat([vp, vs], 1), mask)
            op, os_ = out[:, :Lp], out[:, Lp:]
        xp = xp + va.o_proj(op)
        xp = xp + vl.mlp(vl.post_attention_layernorm(xp))
        xs = xs + ea.o_proj(os_)
        xs = xs + el.mlp(el.post_attention_layernorm(xs), routing)
    return bb.action_out_proj(bb.expert.norm(xs))


def test_prefix_cache_equals_joint_pass(batch):
    policy = tiny(num_experts=4, top_k=2)
    for p in policy.parameters():  # make every weight matter (LoRA B included)
        torch.nn.init.normal_(p, std=0.2) if p.dim() > 1 else None
    noise, t = fixed_noise_time()
    with torch.no_grad():
        inp = policy.prepare(batch)
        cache, pad, context = policy.encode(inp)
        suffix = policy.backbone.embed_suffix(noise, t, inp["state"])
        routing = policy.route(context, suffix)
        two_pass = policy.backbone.suffix_forward(suffix, cache, pad, routing)
        joint = joint_velocity(policy, batch, noise, t, routing)
    assert pad.sum(1)[0] != pad.sum(1)[1]  # different instruction lengths: padding is exercised
    torch.testing.assert_close(two_pass, joint, atol=1e-5, rtol=1e-5)
    assert two_pass.abs().mean() > 1e-2


def test_prefix_padding_is_ignored(batch):
    """Padding an instruction longer must not change anything (positions and masks handle it)."""
    policy = tiny()
    noise, _ = fixed_noise_time()
    a, _ = policy.sample_actions(batch, noise=noise)
    single = {k: (v[:1] if not isinstance(v, list) else v[:1]) for k, v in batch.items()}
    a1, _ = policy.sample_actions(single, noise=noise[:1])  # no padding at all for sample 0 alone
    torch.testing.assert_close(a[:1], a1, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("top_k", [1, 2])
def test_flow_matching_loss_reaches_the_router(batch, top_k):
    policy = tiny(num_experts=4, top_k=top_k)
    for layer in policy.backbone.expert.layers:  # trained experts differ from the base
        torch.nn.init.normal_(layer.mlp.lora_B_up, std=0.5)
    torch.nn.init.normal_(policy.router.mlp[2].weight, std=1.0)  # clear winners: top-k stable under eps
    noise, time = fixed_noise_time()
    out = policy(batch, noise, time)
    out["fm_loss"].backward()  # the task loss only, no balancing term
    g = policy.router.mlp[0].weight.grad
    assert g is not None and g.abs().sum() > 0
    if top_k == 2:  # the mixing weights depend on the logits: autograd must match a central difference
        bias = policy.router.mlp[2].bias
        eps, direction = 1e-2, torch.tensor([1.0, -0.5, 0.25, -0.75])
        with torch.no_grad():
            losses = []
            for sign in (1, -1):
                bias += sign * eps * direction
                moved = policy(batch, noise, time)
                bias -= sign * eps * direction
                assert torch.equal(moved["routing"].indices, out["routing"].indices)  # same experts picked
                losses.append(moved["fm_loss"].item())
        fd = (losses[0] - losses[1]) / (2 * eps)
        assert abs(fd) > 1e-2, "the check would prove nothing"
        assert (bias.grad @ direction).item() == pytest.approx(fd, rel=1e-2)


def test_force_expert_changes_routing_and_actions(batch):
    policy = tiny(num_experts=4)
    for layer in policy.backbone.expert.layers:
        torch.nn.init.normal_(layer.mlp.lora_B_up, std=0.5)
    noise, _ = fixed_noise_time()
    a_free, r_free = policy.sample_actions(batch, noise=noise)
    other = (r_free.indices[0, 0] + 1) % 4
    a_forced, r_forced = policy.sample_actions(batch, noise=noise, force_expert=torch.tensor([other, -1]))
    assert r_forced.indices[0, 0] == other and r_forced.indices[1, 0] == r_free.indices[1, 0]
    assert (a_forced[0] - a_free[0]).abs().max() > 1e-4
    torch.testing.assert_close(a_forced[1], a_free[1])


def test_save_load_round_trip(tmp_path, batch):
    policy = tiny(num_experts=4, top_k=2)
    torch.nn.init.normal_(policy.backbone.expert.layers[1].mlp.lora_B_gate, std=0.5)
    policy.set_normalization(
        {
            "observation.state": {"mean": torch.randn(8), "std": torch.rand(8) + 0.5},
            "action": {"mean": torch.randn(7), "std": torch.rand(7) + 0.5},
        }
    )
    noise, _ = fixed_noise_time()
    want, _ = policy.sample_actions(batch, noise=noise)
    policy.save_pretrained(tmp_path / "full")
    loaded = VLAPolicy.from_pretrained(str(tmp_path / "full"))
    assert loaded.config == policy.config
    torch.testing.assert_close(loaded.sample_actions(batch, noise=noise)[0], want, atol=0, rtol=0)
    # a small checkpoint: trainable weights only, frozen ones from init_from
    for p in policy.backbone.vlm.parameters():
        p.requires_grad_(False)
    policy.save_pretrained(tmp_path / "small", weights="trainable", init_from=str(tmp_path / "full"))
    small = load_file(tmp_path / "small" / "model.safetensors")
    assert not any(k.startswith("backbone.vlm.") for k in small)
    loaded = VLAPolicy.from_pretrained(str(tmp_path / "small"))
    torch.testing.assert_close(loaded.sample_actions(batch, noise=noise)[0], want, atol=0, rtol=0)


def test_tiny16_preset_gives_16_tokens_per_camera_and_round_trips(tmp_path, batch):
    """smolvla-tiny16 (the offline recipe's): pixel shuffle x2 -> (64/8)^2 / 2^2 = 16 tokens per camera,
    against smolvla-tiny's 4; its config (scale factor included) survives save/load bit for bit."""
    lengths = {}
    for name in ("smolvla-tiny", "smolvla-tiny16"):
        policy = VLAPolicy.from_preset(name, num_experts=4)
        inputs = policy.prepare(batch)
        prefix = policy.backbone.embed_prefix(
            inputs["images"], inputs["lang_tokens"], inputs["lang_mask"], inputs["state"]
        )
        lengths[name] = prefix.tokens.shape[1]
    assert lengths["smolvla-tiny16"] - lengths["smolvla-tiny"] == 2 * (16 - 4)  # two cameras
    noise, _ = fixed_noise_time()
    want, _ = policy.sample_actions(batch, noise=noise)
    policy.save_pretrained(tmp_path / "p")
    loaded = VLAPolicy.from_pretrained(str(tmp_path / "p"))
    assert loaded.config.vlm_config["scale_factor"] == 2
    torch.testing.assert_close(loaded.sample_actions(batch, noise=noise)[0], want, atol=0, rtol=0)


def test_random_shift_translates_each_image_by_its_offset():
    img = torch.arange(2 * 3 * 8 * 8, dtype=torch.float32).reshape(2, 3, 8, 8)
    out = random_shift(img, 2, torch.tensor([[2, 2], [0, 4]]))  # (dy, dx) in [0, 4]; 2 = no move
    assert out.shape == img.shape and out[0].equal(img[0])
    assert out[1, :, 2:, :6].equal(img[1, :, :6, 2:])  # down 2, left 2: out[y, x] = img[y - 2, x + 2]
    assert out[1, :, :2, :6].equal(img[1, :, :1, 2:].expand(3, 2, 6))  # the edge row repeated above
    assert out[1, :, 2:, 6:].equal(img[1, :, :6, 7:].expand(3, 6, 2))  # and the edge column to the right


def test_stats_survive_a_trainable_only_save(tmp_path, batch):
    """Fine-tuning sets the dataset's stats on a base checkpoint with other stats: the small checkpoint
    must carry the new ones, not fall back to the base's."""
    base = tiny(num_experts=4)
    base.save_pretrained(tmp_path / "base")  # identity stats
    policy = VLAPolicy.from_pretrained(str(tmp_path / "base"))
    stats = {
        "observation.state": {"mean": torch.randn(8), "std": torch.rand(8) + 0.5},
        "action": {"mean": torch.randn(7), "std": torch.rand(7) + 0.5},
    }
    policy.set_normalization(stats)
    for p in policy.backbone.vlm.parameters():
        p.requires_grad_(False)
    policy.save_pretrained(tmp_path / "small", weights="trainable", init_from=str(tmp_path / "base"))
    loaded = VLAPolicy.from_pretrained(str(tmp_path / "small"))
    for name in ("state_mean", "state_std", "action_mean", "action_std"):
        torch.testing.assert_close(getattr(loaded, name), getattr(policy, name), atol=0, rtol=0)
    noise, _ = fixed_noise_time()
    torch.testing.assert_close(
        loaded.sample_actions(batch, noise=noise)[0], policy.sample_actions(batch, noise=noise)[0]
    )


def test_bad_batches_say_what_is_wrong(batch):
    policy = tiny()
    with pytest.raises(KeyError, match="observation.images.image2"):
        policy.sample_actions({k: v for k, v in batch.items() if k != "observation.images.image2"})
    with pytest.raises(ValueError, match=r"expected \(B, 8\)"):
        policy.sample_actions({**batch, "observation.state": torch.zeros(2, 6)})
    with pytest.raises(ValueError, match=r"expected \(B, 50, 7\)"):
        policy({**batch, "action": torch.zeros(2, 50, 6)})
    with pytest.raises(KeyError, match="action_is_pad"):
        policy({k: v for k, v in batch.items() if k != "action_is_pad"})
    policy.state_mean.fill_(float("nan"))
    with pytest.raises(RuntimeError, match="set_normalization"):
        policy.sample_actions(batch)
    with pytest.raises(ValueError, match="width 6"):
        policy.set_normalization(
            {
                "observation.state": {"mean": [0] * 6, "std": [1] * 6},
                "action": {"mean": [0] * 7, "std": [1] * 7},
            }
        )


def test_bad_checkpoints_say_what_to_change(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        VLAPolicy.from_pretrained(str(tmp_path / "nope"))
    with pytest.raises(RuntimeError, match="huggingface-cli download"):  # HF_HUB_OFFLINE=1 in conftest
        VLAPolicy.from_pretrained("lerobot/smolvla_base")
    policy = tiny()
    policy.save_pretrained(tmp_path / "ck")
    sd = load_file(tmp_path / "ck" / "model.safetensors")
    key = "backbone.state_proj.weight"
    save_file({**sd, key: torch.zeros(3, 3)}, tmp_path / "ck" / "model.safetensors")
    with pytest.raises(ValueError, match="shape mismatch"):
        VLAPolicy.from_pretrained(str(tmp_path / "ck"))
    save_file({k: v for k, v in sd.items() if k != key}, tmp_path / "ck" / "model.safetensors")
    with pytest.raises(KeyError, match="lacks 1 tensors"):
        VLAPolicy.from_pretrained(str(tmp_path / "ck"))
    # a lerobot config whose VLM folder has no tokenizer
    lerobot_dir, vlm_dir = tmp_path / "lr", tmp_path / "vlm"
    lerobot_dir.mkdir(), vlm_dir.mkdir()
    (vlm_dir / "config.json").write_text(json.dumps(policy.config.vlm_config))
    (lerobot_dir / "config.json").write_text(
        json.dumps({"type": "smolvla", "vlm_model_name": str(vlm_dir), "num_vlm_layers": 2})
    )
    with pytest.raises(RuntimeError, match="tokenizer"):
        VLAPolicy.from_pretrained(str(lerobot_dir))


def test_published_smolvla_shapes_give_the_published_trainable_count():
    """The smolvla preset at SmolVLM2-500M's sizes (built on the meta device: no memory, no hub)."""
    from transformers import SmolVLMConfig
    from backbone import VLAConfig
    from smolvla import SmolVLABackbone

    vlm = SmolVLMConfig(
        vision_config=dict(
            hidden_size=768,
            intermediate_size=3072,
            num_hidden_layers=12,
            num_attention_heads=12,
            image_size=512,
            patch_size=16,
        ),
        text_config=dict(
            model_type="llama",
            hidden_size=960,
            intermediate_size=2560,
            num_hidden_layers=32,
            num_attention_heads=15,
            num_key_value_heads=5,
            head_dim=64,
            vocab_size=49280,
        ),
        scale_factor=4,
    ).to_dict()
    with torch.device("meta"):
        bb = SmolVLABackbone(VLAConfig(vlm_config=vlm, num_experts=16, lora_rank=16))
    trainable = sum(
        p.numel() for n, p in bb.named_parameters() if not n.startswith("vlm.") and ".lora_" not in n
    )
    assert trainable == 99_880_992  # SmolVLA's expert + projections, as lerobot reports it
    lora = sum(p.numel() for n, p in bb.named_parameters() if ".lora_" in n)
    assert lora == 16 * 16 * 16 * 3 * (720 + 2048)  # layers x experts x rank x (gate, up, down) x (in + out)
    assert bb.vlm.connector.modality_projection.proj.weight.shape == (960, 12288)
    assert bb.expert.layers[1].self_attn.k_proj.weight.shape == (320, 320)  # cross-attn: VLM K -> expert K
    assert bb.expert.layers[0].self_attn.k_proj.weight.shape == (320, 720)


def write_lerobot_layout(policy, root, stats_layout="buffers", compiled=False):
    """Our tiny policy written the way lerobot saves SmolVLA: its key names, its config, a VLM folder."""
    from transformers import SmolVLMConfig

    ours_to_theirs = (
        ("backbone.vlm.", "model.vlm_with_expert.vlm.model."),
        ("backbone.expert.", "model.vlm_with_expert.lm_expert."),
        ("backbone.", "model."),
    )
    sd = {}
    for k, v in policy.state_dict().items():
        for ours, theirs in ours_to_theirs:
            if k.startswith(ours):
                sd[
                    (theirs.replace("model.", "model._orig_mod.", 1) if compiled else theirs) + k[len(ours) :]
                ] = v
                break
    sd["model.vlm_with_expert.vlm.lm_head.weight"] = torch.zeros(3, 64)  # stored by lerobot, unused
    stats = {
        "observation_state": (policy.state_mean, policy.state_std),
        "action": (policy.action_mean, policy.action_std),
    }
    if stats_layout == "buffers":  # lerobot <= 0.3
        for name, (m, s) in stats.items():
            prefix = "normalize_inputs" if name.startswith("observation") else "normalize_targets"
            sd[f"{prefix}.buffer_{name}.mean"], sd[f"{prefix}.buffer_{name}.std"] = m, s
    root.mkdir()
    save_file({k: v.contiguous() for k, v in sd.items()}, root / "model.safetensors")
    if stats_layout == "processor":  # lerobot >= 0.4
        save_file(
            {
                f"{n.replace('_', '.', 1) if n.startswith('observation') else n}.{s}": t
                for n, (m, sd_) in stats.items()
                for s, t in (("mean", m), ("std", sd_))
            },
            root / "policy_preprocessor_step_3_normalizer_processor.safetensors",
        )
    vlm = root / "vlm"
    SmolVLMConfig(**policy.config.vlm_config).save_pretrained(vlm)
    policy.tokenizer.save_pretrained(vlm)
    cfg = dict(
        type="smolvla",
        vlm_model_name=str(vlm),
        num_vlm_layers=2,
        resize_imgs_with_padding=[64, 64],
        chunk_size=50,
        num_steps=10,
        max_state_dim=32,
        max_action_dim=32,
        tokenizer_max_length=48,
        attention_mode="cross_attn",
        self_attn_every_n_layers=2,
        expert_width_multiplier=0.75,
        input_features={"observation.state": {"type": "STATE", "shape": [8]}},
        output_features={"action": {"type": "ACTION", "shape": [7]}},
    )
    (root / "config.json").write_text(json.dumps(cfg))


@pytest.mark.parametrize("stats_layout,compiled", [("buffers", False), ("processor", True)])
def test_loads_lerobot_checkpoint_layouts(tmp_path, batch, stats_layout, compiled, capsys):
    policy = tiny(num_experts=0)
    policy.set_normalization(
        {
            "observation.state": {"mean": torch.randn(8), "std": torch.rand(8) + 0.5},
            "action": {"mean": torch.randn(7), "std": torch.rand(7) + 0.5},
        }
    )
    write_lerobot_layout(policy, tmp_path / "lr", stats_layout, compiled)
    noise, _ = fixed_noise_time()
    want, _ = policy.sample_actions(batch, noise=noise)
    moe = VLAPolicy.from_pretrained(str(tmp_path / "lr"), num_experts=4, top_k=2)
    n = len(policy.state_dict()) - 4  # every tensor but the 4 stats buffers, which load separately
    assert f"loaded {n}/{n} tensors" in capsys.readouterr().out
    got, routing = moe.sample_actions(batch, noise=noise)
    assert routing.indices.shape == (2, 2)
    torch.testing.assert_close(got, want, atol=1e-6, rtol=0)  # zero-init experts: the published policy
    sd = load_file(tmp_path / "lr" / "model.safetensors")
    save_file(
        {**sd, "model.vlm_with_expert.extra.weight": torch.zeros(1)}, tmp_path / "lr" / "model.safetensors"
    )
    with pytest.raises(KeyError, match="not in smolvla.LEROBOT_KEY_MAP"):
        VLAPolicy.from_pretrained(str(tmp_path / "lr"))


def test_router_can_see_the_noised_chunk(batch):
    policy = tiny(num_experts=4, router_sees_action=True)
    assert policy.router.mlp[0].in_features == 2 * 64 + 48  # [pool(VLM) || W_s s || pool(a_t, t)]
    torch.nn.init.normal_(policy.router.mlp[2].weight, std=5.0)
    noise, time = fixed_noise_time()
    out = policy(batch, noise, time)
    out["loss"].backward()
    assert policy.router.mlp[0].weight.grad[:, -48:].abs().sum() > 0  # the suffix part gets a gradient
    contexts = []
    hook = policy.router.register_forward_hook(lambda m, args, out: contexts.append(args[0]))
    actions, routing = policy.sample_actions(batch, noise=noise)
    hook.remove()
    assert actions.shape == (2, 50, 7) and routing.indices.shape == (2, 1)
    # the router fires at every Euler step, on that step's x_t and t; the first decision is returned
    assert len(contexts) == policy.config.num_steps == 10
    assert all((c[:, -48:] - contexts[0][:, -48:]).abs().max() > 1e-4 for c in contexts[1:])
    torch.testing.assert_close(routing.probs, policy.router(contexts[0]).probs)
    steps = torch.stack(
        [policy.router(c).indices[:, 0] for c in contexts], dim=1
    )  # (2, 10) every step's pick
    assert torch.equal(routing.steps, steps)
    # the chunk's expert: the one most steps used, the lowest id on a tie
    assert chunk_expert(
        routing._replace(steps=torch.tensor([[2, 1, 1, 2, 1], [3, 0, 0, 3, 2]]))
    ).tolist() == [1, 0]
    # without it, once per chunk
    plain, calls = tiny(num_experts=4), []
    hook = plain.router.register_forward_hook(lambda m, args, out: calls.append(1))
    plain.sample_actions(batch, noise=noise)
    hook.remove()
    assert len(calls) == 1


@pytest.mark.parametrize("router_input", ["context", "state"])
def test_a_router_on_the_state_alone_sees_no_image(batch, router_input):
    policy = tiny(num_experts=4, router_input=router_input)
    assert policy.router.mlp[0].in_features == (32 if router_input == "state" else 2 * 64)
    torch.nn.init.normal_(policy.router.mlp[2].weight, std=5.0)
    probs = lambda b: policy.route(policy.encode(policy.prepare(b))[2], None).probs  # (B, E)
    key = "observation.images.image"
    other = probs({**batch, key: torch.rand(batch[key].shape, generator=torch.Generator().manual_seed(1))})
    moved = probs({**batch, "observation.state": batch["observation.state"] + 1.0})
    assert (moved - probs(batch)).abs().max() > 1e-3  # the state reaches the router either way
    if router_input == "state":
        torch.testing.assert_close(other, probs(batch), atol=0, rtol=0)
    else:
        assert (other - probs(batch)).abs().max() > 1e-3  # eq. (2)'s context carries the images


def test_constant_state_dimension_normalises_to_finite_values(batch):
    """A state dimension that never moves in the dataset (std 0) normalises to 0, not NaN: x / (std + eps)."""
    policy = tiny(num_experts=4)
    std = torch.ones(8)
    std[7] = 0.0
    policy.set_normalization(
        {
            "observation.state": {"mean": torch.full((8,), 0.5), "std": std},
            "action": {"mean": torch.zeros(7), "std": torch.ones(7)},
        }
    )
    state = batch["observation.state"].clone()
    state[:, 7] = 0.5  # the dimension's one value
    const = {**batch, "observation.state": state}
    normalised = policy.prepare(const)["state"]  # (B, 32)
    assert torch.equal(normalised[:, 7], torch.zeros(2)) and torch.isfinite(normalised).all()
    out = policy(const, *fixed_noise_time())
    assert torch.isfinite(out["loss"]) and torch.isfinite(out["routing"].probs).all()


def test_routing_alone_equals_routing_inside_a_padded_batch(batch):
    """Sample 1's short instruction is right-padded in the batch: its router context (a mean over real
    prefix tokens only), routing and actions must not depend on the padding."""
    policy = tiny(num_experts=4, top_k=2)
    torch.nn.init.normal_(policy.router.mlp[2].weight, std=1.0)  # probabilities far from uniform
    for layer in policy.backbone.expert.layers:
        torch.nn.init.normal_(layer.mlp.lora_B_up, std=0.5)
    noise, _ = fixed_noise_time()
    a, r = policy.sample_actions(batch, noise=noise)
    alone = {k: v[1:] for k, v in batch.items()}
    inp = policy.prepare(batch)
    assert inp["lang_mask"][1].sum() < inp["lang_mask"][0].sum()  # sample 1 is padded in the batch
    a1, r1 = policy.sample_actions(alone, noise=noise[1:])
    torch.testing.assert_close(r.probs[1:], r1.probs, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(a[1:], a1, atol=1e-5, rtol=1e-5)


def test_constant_action_dimension_normalises_to_finite_values(batch):
    """An action dimension that never moves (std 0, e.g. a gripper always open) normalises to 0 as training
    targets, not inf/NaN; sampled back, it is exactly its one value."""
    policy = tiny(num_experts=4)
    std = torch.ones(7)
    std[6] = 0.0
    policy.set_normalization(
        {
            "observation.state": {"mean": torch.zeros(8), "std": torch.ones(8)},
            "action": {"mean": torch.full((7,), -1.0), "std": std},
        }
    )
    action = batch["action"].clone()
    action[..., 6] = -1.0  # the dimension's one value
    const = {**batch, "action": action}
    targets = policy.prepare(const, train=True)["actions"]  # (B, H, 32)
    assert torch.equal(targets[..., 6], torch.zeros(2, 50)) and torch.isfinite(targets).all()
    assert torch.isfinite(policy(const, *fixed_noise_time())["loss"])
    sampled, _ = policy.sample_actions(const, noise=fixed_noise_time()[0])
    assert torch.equal(sampled[..., 6], torch.full((2, 50), -1.0))


def test_delta_actions_add_back_the_raw_state_under_real_stats(batch):
    """delta_action_dims: the model learns a - s on dims 0-5 of the RAW state s, and sampling adds the raw s
    back (not the normalised one: with identity stats the two are equal and a swap would go unseen)."""
    stats = {
        "observation.state": {"mean": torch.linspace(-1, 1, 8), "std": torch.linspace(0.5, 3, 8)},
        "action": {"mean": torch.full((7,), 0.2), "std": torch.full((7,), 0.7)},
    }
    plain, delta = tiny(num_experts=2), tiny(num_experts=2, delta_action_dims=6)
    plain.set_normalization(stats)
    delta.set_normalization(stats)
    noise, time = fixed_noise_time()
    s = batch["observation.state"][:, None, :6]  # (B, 1, 6) raw
    a_plain, a_delta = (
        plain.sample_actions(batch, noise=noise)[0],
        delta.sample_actions(batch, noise=noise)[0],
    )
    torch.testing.assert_close(a_delta[..., :6], a_plain[..., :6] + s)
    torch.testing.assert_close(a_delta[..., 6:], a_plain[..., 6:])
    shifted = delta.prepare(batch, train=True)["actions"] - plain.prepare(batch, train=True)["actions"]
    torch.testing.assert_close(shifted[..., :6], -s.expand(-1, 50, -1) / 0.7)  # (a - s - mean) / std
